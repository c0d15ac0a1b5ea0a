"""Per-sequence tensors the models need, computed once: nominal frames, ULS prior, ground truth."""

from __future__ import annotations

import numpy as np
import roma
import torch
from torch import Tensor

from nrio.data.sequence import Sequence
from nrio.geometry.nominal import nominal_frames
from nrio.lsq.uls import solve_sequence

STEP_KEYS = (
    "n_center",
    "n_rot",
    "ranges",
    "mask",
    "uls_pos_w",
    "uls_valid",
    "uls_R_w",
    "gt_p_w",
    "gt_R_w",
)
STATIC_KEYS = ("anchors_w", "tags_b", "tag_valid", "planar", "height")


def prepare_sequence(
    seq: Sequence, uls: dict | None = None, dtype: torch.dtype = torch.float32
) -> dict[str, Tensor]:
    """Tensors of one sequence: per step [T, ...] (STEP_KEYS) and static ones (STATIC_KEYS).

    Args:
        uls: keyword arguments of `solve_poses` for the least-squares prior (default: the
            paper's squared residual).
    """
    uls = dict(uls or {})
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
    }
    if seq.has_gt:
        gt = seq.gt_at_steps()
        out["gt_p_w"] = torch.from_numpy(gt[:, :3])
        out["gt_R_w"] = roma.unitquat_to_rotmat(torch.from_numpy(gt[:, 3:]))
    return {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in out.items()}


def first_valid_uls(prep: dict[str, Tensor]) -> int:
    """Index of the first step whose ULS solution is valid (0 if none is)."""
    valid = prep["uls_valid"].numpy()
    return int(np.argmax(valid)) if valid.any() else 0
