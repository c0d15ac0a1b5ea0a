"""Absolute pose error (APE) of estimated trajectories against ground truth.

No alignment is applied (as in the paper): estimates are compared in W as they are. Ground truth
is interpolated at the estimate's timestamps (linear position, slerp rotation).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from nrio.data.sequence import Sequence
from nrio.data.trajectory import Trajectory
from nrio.geometry.poses import interpolate_poses


def frame_errors(est: Trajectory, seq: Sequence) -> dict[str, np.ndarray]:
    """Per-frame errors: ``xy``, ``xyz``, ``z`` (m) and ``rot_deg`` (degrees)."""
    if not seq.has_gt:
        raise ValueError(f"sequence {seq.name!r} has no ground truth: no metrics")
    gt = interpolate_poses(seq.gt_t, seq.gt, est.t)
    d = est.poses[:, :3] - gt[:, :3]
    rot = Rotation.from_quat(gt[:, 3:]).inv() * Rotation.from_quat(est.poses[:, 3:])
    return {
        "xy": np.linalg.norm(d[:, :2], axis=1),
        "xyz": np.linalg.norm(d, axis=1),
        "z": np.abs(d[:, 2]),
        "rot_deg": np.degrees(rot.magnitude()),
    }


def summarize(errors: dict[str, np.ndarray], valid: np.ndarray) -> dict[str, float]:
    """RMSE (and mean, median, max for xy/xyz) of pooled per-frame errors."""
    out: dict[str, float] = {}
    for k in ("xy", "xyz", "z", "rot_deg"):
        e = errors[k]
        out[f"ape_{k}_rmse"] = float(np.sqrt(np.mean(e**2)))
    for k in ("xy", "xyz"):
        e = errors[k]
        out[f"ape_{k}_mean"] = float(np.mean(e))
        out[f"ape_{k}_median"] = float(np.median(e))
        out[f"ape_{k}_max"] = float(np.max(e))
    out["num_frames"] = int(len(valid))
    out["valid_fraction"] = float(np.mean(valid)) if len(valid) else 0.0
    return out


def concat_errors(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
