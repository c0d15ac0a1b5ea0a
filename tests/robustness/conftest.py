"""Shared test doubles of the fault tests."""

from __future__ import annotations

import errno
import os

import pytest


class _FullDisk:
    """A file whose writes fill the disk: a part is written, then ENOSPC."""

    def __init__(self, f):
        self.f = f

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()

    def write(self, data):
        self.f.write(data[: len(data) // 2])  # half of it fits, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device")


@pytest.fixture
def full_disk(monkeypatch):
    """``full_disk(module)``: every ``os.fdopen`` of ``module`` opens a file on a full disk."""
    real_fdopen = os.fdopen

    def apply(module):
        monkeypatch.setattr(module.os, "fdopen", lambda fd, mode: _FullDisk(real_fdopen(fd, mode)))

    return apply
