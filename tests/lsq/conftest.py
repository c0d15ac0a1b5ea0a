"""The least-squares core run by the interpreter: the reference of the compiled kernels."""

from __future__ import annotations

import importlib.util

import pytest

from nrio.lsq import core


@pytest.fixture(scope="session")
def interpreted_core():
    """A second copy of `nrio.lsq.core`, executed with ``_INTERPRETED`` set: the same source,
    its kernels left uncompiled. A `FrameSolver` whose ``kernels`` are set to it runs them."""
    spec = importlib.util.spec_from_file_location("nrio_lsq_core_interpreted", core.__file__)
    module = importlib.util.module_from_spec(spec)
    module._INTERPRETED = True
    spec.loader.exec_module(module)
    assert not module._COMPILED
    return module
