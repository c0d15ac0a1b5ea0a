"""TUM trajectory files (``t x y z qx qy qz qw`` per line), readable by evo.

Writes are atomic: the text is formatted in memory, written to a temporary file in the target's
own directory (fsync'd) and moved into place with ``os.replace``, so a full disk or a crash
never leaves a truncated trajectory under the real name. Non-finite poses are refused: no NaN or
inf ever reaches a trajectory file.
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path

import numpy as np

FMT = "%.6f %.6f %.6f %.6f %.9f %.9f %.9f %.9f"


def write_tum(path: str | Path, t: np.ndarray, poses: np.ndarray) -> Path:
    """Write poses [T, 7] at times t [T] atomically (temporary file + os.replace).

    Raises:
        ValueError: on mismatched shapes or any non-finite time or pose (the file is not touched).
    """
    path = Path(path)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape != (len(t), 7):
        raise ValueError(f"{path}: expected poses of shape ({len(t)}, 7), got {poses.shape}")
    data = np.concatenate([t[:, None], poses], axis=1)
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(
            f"{path}: refusing to write non-finite poses ({int(bad.sum())} row(s), first at "
            f"index {i}, t={t[i]!r})"
        )
    buf = io.StringIO()
    np.savetxt(buf, data, fmt=FMT)
    atomic_write_text(path, buf.getvalue())
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` through a temporary file in the same directory and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Times [T] and poses [T, 7] of a TUM file.

    Raises:
        ValueError: naming the file, for a wrong number of columns or a non-finite value.
    """
    data = np.loadtxt(path, comments="#", ndmin=2)
    if data.shape[1] != 8:
        raise ValueError(f"{path}: expected 8 columns (t x y z qx qy qz qw), got {data.shape[1]}")
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        raise ValueError(f"{path}: non-finite value on data row {int(np.argmax(bad)) + 1}")
    return data[:, 0], data[:, 1:]
