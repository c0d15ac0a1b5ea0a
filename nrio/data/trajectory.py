"""An estimated trajectory: what every method (baseline or trained model) returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Trajectory:
    """Poses of B in W at the step times of a sequence.

    Attributes:
        t: [T] seconds.
        poses: [T, 7] x y z qx qy qz qw (finite everywhere).
        valid: [T] True where the method produced an estimate from that step's data; False
            where it could not (e.g. too few ranges) and carried an earlier estimate forward.
        info: per-frame diagnostics ([T] arrays, e.g. ``num_ranges``, ``dop``).
    """

    t: np.ndarray
    poses: np.ndarray
    valid: np.ndarray
    info: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=np.float64)
        self.poses = np.asarray(self.poses, dtype=np.float64)
        self.valid = np.asarray(self.valid, dtype=bool)
        if self.poses.shape != (len(self.t), 7) or self.valid.shape != self.t.shape:
            raise ValueError(
                f"trajectory shapes disagree: t {self.t.shape}, poses {self.poses.shape}, "
                f"valid {self.valid.shape}"
            )
        if not np.isfinite(self.poses).all():
            raise ValueError("trajectory contains non-finite poses")


def hold_last_valid(poses: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Replace invalid rows by the last valid one (the first valid one before it appears)."""
    if valid.all() or not valid.any():
        return poses
    idx = np.where(valid, np.arange(len(valid)), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = int(np.argmax(valid))
    return poses[idx]
