"""Absolute pose error (APE) of estimated trajectories against ground truth.

No alignment is applied (as in the paper): estimates are compared in W as they are. Ground truth
is interpolated at the estimate's timestamps (linear position, slerp rotation); frames outside
the ground truth's time span are not scored (`gt_covered`), and the rotation is scored only on
frames where the method estimates one (`Trajectory.rot_valid`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from nrio.data.sequence import Sequence
from nrio.data.trajectory import Trajectory
from nrio.geometry.poses import interpolate_poses

LOW_VALID_FRACTION = 0.5  # a split whose method estimated fewer frames than this is flagged


def gt_covered(seq: Sequence, t: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """[T] True where ``t`` lies inside the ground truth's time span (all False without one)."""
    t = np.asarray(t, dtype=np.float64)
    if not seq.has_gt:
        return np.zeros(t.shape, dtype=bool)
    return (t >= seq.gt_t[0] - tol) & (t <= seq.gt_t[-1] + tol)


def frame_errors(est: Trajectory, seq: Sequence) -> dict[str, np.ndarray]:
    """Per-frame errors: ``xy``, ``xyz``, ``z`` (m) and ``rot_deg`` (degrees; NaN where
    ``est.rot_valid`` is False: no rotation was estimated there).

    The frames of ``est`` must lie inside the ground truth's span (`gt_covered`).
    """
    if not seq.has_gt:
        raise ValueError(f"sequence {seq.name!r} has no ground truth: no metrics")
    gt = interpolate_poses(seq.gt_t, seq.gt, est.t)
    d = est.poses[:, :3] - gt[:, :3]
    rot = Rotation.from_quat(gt[:, 3:]).inv() * Rotation.from_quat(est.poses[:, 3:])
    return {
        "xy": np.linalg.norm(d[:, :2], axis=1),
        "xyz": np.linalg.norm(d, axis=1),
        "z": np.abs(d[:, 2]),
        "rot_deg": np.where(est.rot_valid, np.degrees(rot.magnitude()), np.nan),
    }


def summarize(errors: dict[str, np.ndarray], valid: np.ndarray) -> dict[str, float]:
    """RMSE (and mean, median, max for xy/xyz) of pooled per-frame errors.

    ``ape_rot_deg_rmse`` pools the frames with a rotation estimate (``rot_deg`` not NaN) and is
    absent where there is none; ``rot_fraction`` is their share when it is not 1.
    """
    out: dict[str, float] = {}
    for k in ("xy", "xyz", "z"):
        e = errors[k]
        out[f"ape_{k}_rmse"] = float(np.sqrt(np.mean(e**2)))
    rot = errors["rot_deg"][np.isfinite(errors["rot_deg"])]
    if len(rot):
        out["ape_rot_deg_rmse"] = float(np.sqrt(np.mean(rot**2)))
    if len(rot) < len(errors["rot_deg"]):
        out["rot_fraction"] = len(rot) / max(len(errors["rot_deg"]), 1)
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
