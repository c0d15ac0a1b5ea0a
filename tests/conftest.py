"""Shared fixtures: tiny in-memory sequences with exact geometry."""

from __future__ import annotations

import pytest

from nrio.data.sequence import Sequence
from nrio.data.synthetic import make_sequence


@pytest.fixture
def seq6() -> Sequence:
    return make_sequence(planar=False)


@pytest.fixture
def seq_planar() -> Sequence:
    return make_sequence(planar=True)


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, tmp_path_factory, monkeypatch):
    """Keep the sequence cache of each test in its own temporary folder. The simulated datasets
    of the configs (``${nrio.sim:scene,seed}``, under ``$NRIO_CACHE_DIR/sim``) are generated
    once per test run and shared: a dataset is a function of its scene config and seed."""
    shared = tmp_path_factory.getbasetemp() / "sim_cache"  # one folder per pytest run
    shared.mkdir(exist_ok=True)
    cache = tmp_path / "cache"
    cache.mkdir(exist_ok=True)
    (cache / "sim").symlink_to(shared, target_is_directory=True)
    monkeypatch.setenv("NRIO_CACHE_DIR", str(cache))
