"""The least-squares core run by the interpreter: the reference of the compiled kernels."""

from __future__ import annotations

import functools
import importlib.util

import pytest

from nrio.lsq import core


@functools.cache
def _interpreted_copy():
    spec = importlib.util.spec_from_file_location("nrio_lsq_core_interpreted", core.__file__)
    module = importlib.util.module_from_spec(spec)
    module._INTERPRETED = True
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def interpreted_core():
    """A second copy of `nrio.lsq.core`, executed with ``_INTERPRETED`` set (loaded once): the
    same source, its kernels left uncompiled. A `FrameSolver` whose ``kernels`` are set to it
    runs them."""
    module = _interpreted_copy()
    assert not module._COMPILED
    return module
