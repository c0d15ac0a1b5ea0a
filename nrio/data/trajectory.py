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
        rot_valid: [T] False where the method has no estimate of the rotation at all (one tag,
            or tags on a line, and no IMU): the pose's rotation is then a placeholder (identity
            or carried) and no rotation error is scored for that frame. Default: all True (the
            rotation is scored wherever the position is, held frames included).
    """

    t: np.ndarray
    poses: np.ndarray
    valid: np.ndarray
    info: dict[str, np.ndarray] = field(default_factory=dict)
    rot_valid: np.ndarray | None = None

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
        if self.rot_valid is None:
            self.rot_valid = np.ones(self.t.shape, dtype=bool)
        self.rot_valid = np.broadcast_to(np.asarray(self.rot_valid, dtype=bool), self.t.shape)
        self.rot_valid = self.rot_valid.copy()

    def subset(self, keep: np.ndarray) -> Trajectory:
        """The frames where ``keep`` [T] is True (e.g. those the ground truth covers)."""
        keep = np.asarray(keep, dtype=bool)
        return Trajectory(
            self.t[keep],
            self.poses[keep],
            self.valid[keep],
            {k: np.asarray(v)[keep] for k, v in self.info.items()},
            self.rot_valid[keep],
        )


def hold_last_valid(poses: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Replace invalid rows by the last valid one (the first valid one before it appears)."""
    if valid.all() or not valid.any():
        return poses
    idx = np.where(valid, np.arange(len(valid)), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = int(np.argmax(valid))
    return poses[idx]
