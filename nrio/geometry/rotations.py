"""Rotation helpers on torch (roma underneath): the 6-D representation and planar projection."""

from __future__ import annotations

import roma
import torch
from torch import Tensor


def rotmat_to_6d(R: Tensor) -> Tensor:
    """First two columns of rotation matrices [..., 3, 3] -> [..., 6] (continuous; Zhou 2019)."""
    return R[..., :, :2].transpose(-1, -2).reshape(*R.shape[:-2], 6)


def yaw_of(R: Tensor) -> Tensor:
    """Yaw (ZYX) of rotation matrices [..., 3, 3]."""
    return torch.atan2(R[..., 1, 0], R[..., 0, 0])


def yaw_rotmat(yaw: Tensor) -> Tensor:
    """Rotations about z [..., 3, 3]."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    z, o = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack(
        [torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2
    )


def poses_to_pr(poses: Tensor) -> tuple[Tensor, Tensor]:
    """[..., 7] (xyz, quaternion xyzw) -> position [..., 3], rotation matrix [..., 3, 3]."""
    return poses[..., :3], roma.unitquat_to_rotmat(poses[..., 3:7])


def pr_to_poses(p: Tensor, R: Tensor) -> Tensor:
    return torch.cat([p, roma.rotmat_to_unitquat(R)], dim=-1)
