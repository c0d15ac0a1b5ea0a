"""Per-sequence tensors the models need, computed once: nominal frames, ULS prior, ground truth."""

from __future__ import annotations

import numpy as np
import roma
import torch
from torch import Tensor

from nrio.data.sequence import Sequence
from nrio.geometry.nominal import nominal_frames
from nrio.lsq.bias import PairBias
from nrio.lsq.uls import rotation_observable, solve_sequence
from nrio.models.fusion import IMU_INPUTS, STATIC_INPUTS, STEP_INPUTS

# the model's per-step inputs and the training targets
STEP_KEYS = STEP_INPUTS + IMU_INPUTS + ("gt_p_w", "gt_R_w", "gt_v_w")
IMU_KEYS = ("imu", "imu_dt", "imu_mask")  # [T, S, ...]: padded to the batch's largest S


def imu_slots_used(imu_mask: Tensor) -> int:
    """The most IMU samples any step of ``imu_mask`` [..., S] holds (at least 1): the slots
    worth keeping. A step's samples fill its first slots (`imu_per_step`) and the rest is zero
    padding the IR masks out, so cutting it changes no value; a sequence pads every step to
    its longest (one 9 s gap in a tunnel flight: 180 slots where its steps hold 20)."""
    return max(int(imu_mask.sum(-1).max()), 1) if imu_mask.numel() else 1


# the model's per-sequence inputs, ULS's side prior, the anchors before a batch pads them, and
# whether the tags can fix the rotation
STATIC_KEYS = STATIC_INPUTS + ("side", "num_anchors", "rot_observed")


def prepare_sequence(
    seq: Sequence,
    uls: dict | None = None,
    dtype: torch.dtype = torch.float32,
    *,
    range_bias: PairBias | None = None,
) -> dict[str, Tensor]:
    """Tensors of one sequence: per step [T, ...] (STEP_KEYS) and static ones (STATIC_KEYS).

    Args:
        uls: keyword arguments of `solve_poses` for the least-squares prior (default: the
            paper's squared residual).
        range_bias: per tag-anchor pair biases removed from the ranges before anything reads
            them (the ULS prior included): the ``range_bias`` option of ``nrio-train``.
    """
    uls = dict(uls or {})
    if range_bias is not None:
        seq = range_bias.corrected(seq)
    in_range = seq.mask.any(axis=1)  # [T, A]
    center, rot = nominal_frames(seq.anchors_w, in_range)
    res = solve_sequence(seq, **uls)
    out = {
        "n_center": torch.from_numpy(center),
        "n_rot": torch.from_numpy(rot),
        "ranges": torch.from_numpy(seq.ranges),
        "mask": torch.from_numpy(seq.mask),
        "uls_pos_w": res.poses[:, :3],
        "uls_valid": res.valid,
        "uls_R_w": roma.unitquat_to_rotmat(res.poses[:, 3:]),
        "anchors_w": torch.from_numpy(seq.anchors_w),
        "tags_b": torch.from_numpy(seq.tags_b),
        "tag_valid": torch.ones(seq.num_tags, dtype=torch.bool),
        "planar": torch.tensor(bool(seq.meta.planar)),
        "height": torch.tensor(float(seq.meta.height or 0.0)),
        "side": torch.tensor(float(seq.meta.side or 0.0)),  # ULS's side prior (0: none)
        "num_anchors": torch.tensor(seq.num_anchors),  # before a batch pads the anchors
        # whether the tags can fix the rotation (one tag or tags on a line cannot)
        "rot_observed": torch.tensor(rotation_observable(seq.tags_b, seq.meta.planar)),
    }
    out["step_dt"] = torch.from_numpy(step_durations(seq.t))
    if seq.has_imu:
        out.update(imu_per_step(seq.t, seq.imu_t, seq.imu))
    if seq.has_gt and seq.gt_covered().all():  # training targets (train / val: all covered)
        gt = seq.gt_at_steps()
        out["gt_p_w"] = torch.from_numpy(gt[:, :3])
        out["gt_R_w"] = roma.unitquat_to_rotmat(torch.from_numpy(gt[:, 3:]))
        out["gt_v_w"] = torch.from_numpy(gt_velocity(seq))
    return {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in out.items()}


def step_durations(t: np.ndarray) -> np.ndarray:
    """[T] seconds since the previous step (the first step gets the median step duration)."""
    dt = np.diff(t, prepend=np.nan)
    dt[0] = np.median(dt[1:]) if len(t) > 1 else 0.0
    return dt


def imu_per_step(
    t: np.ndarray, imu_t: np.ndarray, imu: np.ndarray, max_gap: float = 0.1
) -> dict[str, Tensor]:
    """The IMU samples of each step, padded: those in ``(t[k-1], t[k]]`` belong to step k.

    Returns ``imu`` [T, S, 6] (body frame, as measured), ``imu_dt`` [T, S] (each sample's
    integration weight: the time since the previous sample, capped at ``max_gap`` seconds so
    that a gap in the IMU stream is not integrated as one long sample; 0 for the stream's
    first sample) and ``imu_mask`` [T, S];
    S is the largest number of samples of any step (at least 1). Steps may hold different
    numbers of samples (IMU rate changes, dropped samples); the padding is masked. The first
    step keeps only the samples within one step duration before it.
    """
    T = len(t)
    dt_step = step_durations(t)
    step = np.searchsorted(t, imu_t, side="left")  # t[k-1] < imu_t <= t[k]
    keep = step < T
    keep &= (step > 0) | (imu_t > t[0] - dt_step[0])
    idx = np.nonzero(keep)[0]
    step = step[idx]
    w = imu_sample_weights(imu_t, None, max_gap)[idx]
    counts = np.bincount(step, minlength=T)
    S = max(int(counts.max()) if len(counts) else 0, 1)
    first = np.cumsum(counts) - counts  # index (in idx) of each step's first sample
    slot = np.arange(len(idx)) - first[step]
    samples = np.zeros((T, S, 6))
    weights = np.zeros((T, S))
    mask = np.zeros((T, S), dtype=bool)
    samples[step, slot] = imu[idx]
    weights[step, slot] = w
    mask[step, slot] = True
    return {
        "imu": torch.from_numpy(samples),
        "imu_dt": torch.from_numpy(weights),
        "imu_mask": torch.from_numpy(mask),
    }


def imu_sample_weights(imu_t: np.ndarray, prev_t: float | None, max_gap: float = 0.1) -> np.ndarray:
    """Integration weight of each IMU sample: the time since the previous sample (``prev_t``
    for the first one; 0 when the stream starts here), capped at ``max_gap`` seconds."""
    prev = imu_t[:1] if prev_t is None else [prev_t]
    return np.minimum(np.diff(imu_t, prepend=prev), max_gap)


def gt_velocity(seq: Sequence) -> np.ndarray:
    """[T, 3] ground-truth velocity in W at the steps (central differences of the ground truth)."""
    gt_t, p = seq.gt_t, seq.gt[:, :3]
    if len(gt_t) < 2:
        return np.zeros((len(seq.t), 3))
    v = np.gradient(p, gt_t, axis=0)
    return np.stack([np.interp(seq.t, gt_t, v[:, i]) for i in range(3)], axis=-1)


def height_prior(seqs: list[Sequence]) -> tuple[float, float]:
    """Mean and std (m) of the ground-truth heights of ``seqs`` at their steps: what a model
    trained on these flights knows of a flight's height before its first range
    (``model.start_height_prior``; the start prior of `nrio.sim.report`'s bound).

    Raises:
        ValueError: naming the sequence, if there are none, one is planar (its height is known,
            there is nothing to fuse) or has no ground truth.
    """
    if not seqs:
        raise ValueError("a height prior needs train sequences, and there are none")
    z = []
    for seq in seqs:
        if seq.meta.planar:
            raise ValueError(
                f"sequence {seq.name!r} is planar (its height is known): a start height prior "
                "is for 3-D flights"
            )
        z.append(seq.gt_at_steps()[:, 2])
    heights = np.concatenate(z)
    return float(heights.mean()), float(max(heights.std(), 1e-3))
