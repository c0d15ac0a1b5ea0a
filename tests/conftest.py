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
def _isolated_cache(tmp_path, monkeypatch):
    """Keep the sequence cache of each test in its own temporary folder."""
    monkeypatch.setenv("NRIO_CACHE_DIR", str(tmp_path / "cache"))
