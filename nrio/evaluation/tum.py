"""TUM trajectory files (``t x y z qx qy qz qw`` per line), readable by evo."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def write_tum(path: str | Path, t: np.ndarray, poses: np.ndarray) -> Path:
    """Write poses [T, 7] at times t [T] atomically (temporary file + os.replace)."""
    path = Path(path)
    data = np.concatenate([np.asarray(t)[:, None], np.asarray(poses)], axis=1)
    if not np.isfinite(data).all():
        raise ValueError(f"{path}: refusing to write non-finite poses")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    np.savetxt(tmp, data, fmt="%.6f %.6f %.6f %.6f %.9f %.9f %.9f %.9f")
    os.replace(tmp, path)
    return path


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Times [T] and poses [T, 7] of a TUM file."""
    data = np.loadtxt(path, comments="#", ndmin=2)
    if data.shape[1] != 8:
        raise ValueError(f"{path}: expected 8 columns (t x y z qx qy qz qw), got {data.shape[1]}")
    return data[:, 0], data[:, 1:]
