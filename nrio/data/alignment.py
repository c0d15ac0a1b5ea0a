"""Checks of how a recording's sensors line up: clock offset and IMU mounting.

Recordings rarely share one clock, and the ground truth's body frame is rarely the IMU's.
meta.yaml states both (`gt_time_offset`, `imu_time_offset`, `imu_rotation`; applied on load,
docs/data_format.md); these estimates, run by the load report, say when a recording looks as if
it needs them:

- `estimate_gt_time_offset`: the shift of the ground truth's clock that best explains the ranges
  (each range against the distance from the ground-truth tag position to its anchor, after a
  constant bias per tag-anchor pair);
- `gravity_tilt_deg`: the angle between "up" and the mean specific force of the IMU turned into
  W by the ground truth's attitude (gravity dominates it over any recording that starts and ends
  at similar speeds).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from nrio.data.sequence import Sequence
from nrio.geometry.poses import interpolate_poses

MAX_SAMPLES = 1500  # ranges used for the clock estimate (evenly spread over the sequence)
SEARCH_S = 1.0  # s: offsets searched either side of 0
COARSE_STEP_S = 0.05
FINE_STEP_S = 0.005
MIN_GAIN = 0.8  # the best offset must explain the ranges this much better than 0 to count
GRAVITY_RANGE = (7.0, 12.5)  # m/s^2: a mean specific force outside this is not gravity's
MIN_SPAN_S = 10.0  # s of ground truth the clock estimate needs (shorter: not estimated)


class _GroundTruth:
    """The ground truth's tag positions at any times in its span (one Slerp for all calls)."""

    def __init__(self, seq: Sequence):
        self.seq = seq
        self.slerp = Slerp(seq.gt_t, Rotation.from_quat(seq.gt[:, 3:])) if len(seq.gt) > 1 else None

    def tags_w(self, t: np.ndarray, tag: np.ndarray) -> np.ndarray:
        s = self.seq
        p = np.stack([np.interp(t, s.gt_t, s.gt[:, a]) for a in range(3)], axis=-1)
        rot = (
            self.slerp(t) if self.slerp is not None else Rotation.from_quat(s.gt[[0] * len(t), 3:])
        )
        return p + rot.apply(s.tags_b[tag])


def _range_misfit(gt: _GroundTruth, k, i, j, offset: float) -> float:
    """Robust spread (m) of range minus ground-truth distance with the ground truth's times
    shifted by ``offset`` (a range at t is compared with the ground truth at t - offset), after
    a mean bias per pair; inf when too few ranges fall inside the shifted span."""
    seq = gt.seq
    t = seq.t[k] - offset
    inside = (t >= seq.gt_t[0]) & (t <= seq.gt_t[-1])
    if inside.sum() < 20:
        return np.inf
    k, i, j, t = k[inside], i[inside], j[inside], t[inside]
    r = seq.ranges[k, i, j] - np.linalg.norm(gt.tags_w(t, i) - seq.anchors_w[j], axis=-1)
    pair = i * seq.num_anchors + j
    n = np.bincount(pair)
    r = r - (np.bincount(pair, weights=r) / np.maximum(n, 1))[pair]
    return float(np.median(np.abs(r)))


def estimate_gt_time_offset(seq: Sequence) -> tuple[float, float, float] | None:
    """(offset, misfit at the offset, misfit at 0): the seconds to add to the ground truth's
    times that best explain the ranges (meta.yaml's ``gt_time_offset``), searched within
    ±`SEARCH_S`; None without ground truth, with less than `MIN_SPAN_S` of it or with too few
    ranges inside it."""
    if not seq.has_gt or seq.gt_t[-1] - seq.gt_t[0] < MIN_SPAN_S:
        return None
    k, i, j = np.nonzero(seq.mask)
    if len(k) < 50:
        return None
    pick = np.unique(np.linspace(0, len(k) - 1, min(MAX_SAMPLES, len(k))).astype(np.int64))
    k, i, j = k[pick], i[pick], j[pick]
    gt = _GroundTruth(seq)
    at_zero = _range_misfit(gt, k, i, j, 0.0)
    if not np.isfinite(at_zero):
        return None
    grid = np.arange(-SEARCH_S, SEARCH_S + 1e-9, COARSE_STEP_S)
    cost = np.array([_range_misfit(gt, k, i, j, o) for o in grid])
    best = float(grid[int(np.argmin(cost))])
    fine = np.arange(best - COARSE_STEP_S, best + COARSE_STEP_S + 1e-9, FINE_STEP_S)
    cost = np.array([_range_misfit(gt, k, i, j, o) for o in fine])
    b = int(np.argmin(cost))
    return float(fine[b]), float(cost[b]), at_zero


def gravity_tilt_deg(seq: Sequence, max_samples: int = 20000) -> float | None:
    """Degrees between W's up and the mean IMU specific force turned into W by the ground
    truth's attitude (a correctly mounted IMU gives a few degrees at most); None without IMU or
    ground truth overlapping it, or when the mean is not gravity's size (`GRAVITY_RANGE`)."""
    if not (seq.has_imu and seq.has_gt):
        return None
    inside = (seq.imu_t >= seq.gt_t[0]) & (seq.imu_t <= seq.gt_t[-1])
    idx = np.flatnonzero(inside)
    if len(idx) < 10:
        return None
    idx = idx[np.unique(np.linspace(0, len(idx) - 1, min(max_samples, len(idx))).astype(int))]
    att = Rotation.from_quat(interpolate_poses(seq.gt_t, seq.gt, seq.imu_t[idx])[:, 3:])
    f_w = att.apply(seq.imu[idx, :3]).mean(0)
    norm = np.linalg.norm(f_w)
    if not GRAVITY_RANGE[0] < norm < GRAVITY_RANGE[1]:  # not gravity-dominated: no verdict
        return None
    return float(np.degrees(np.arccos(np.clip(f_w[2] / norm, -1.0, 1.0))))
