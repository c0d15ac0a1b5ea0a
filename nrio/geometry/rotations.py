"""Rotation helpers on torch (roma underneath): the 6-D representation and planar projection."""

from __future__ import annotations

import math

import roma
import torch
from torch import Tensor


def rotmat_to_6d(R: Tensor) -> Tensor:
    """First two columns of rotation matrices [..., 3, 3] -> [..., 6] (continuous; Zhou 2019)."""
    return R[..., :, :2].transpose(-1, -2).reshape(*R.shape[:-2], 6)


# [9, 3]: row 3 i + j of the map w -> [w]x, the cross-product matrix ([w]x v = w x v)
_SKEW = torch.tensor(
    [[0, 0, 0], [0, 0, -1], [0, 1, 0], [0, 0, 1], [0, 0, 0], [-1, 0, 0], [0, -1, 0], [1, 0, 0],
     [0, 0, 0]],
    dtype=torch.float64,
)  # fmt: skip
_EYE = torch.eye(3, dtype=torch.float64)


def rotvec_to_rotmat(w: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] of rotation vectors [..., 3]: Rodrigues' formula
    ``cos(t) I + sin(t)/t [w]x + (1 - cos t)/t^2 w w^T`` (t = |w|), its coefficients as sincs,
    exact and differentiable at t = 0. The same function as `roma.rotvec_to_rotmat` in half of
    its tensor operations: the online step's rotation updates, at batch 1, are bound by them."""
    t = torch.linalg.vector_norm(w, dim=-1)[..., None, None]
    half = torch.sinc(t / (2 * math.pi))  # sin(t/2) / (t/2)
    K = (_SKEW.to(w) @ w[..., None]).view(*w.shape[:-1], 3, 3)
    wwT = w[..., :, None] * w[..., None, :]
    return torch.cos(t) * _EYE.to(w) + torch.sinc(t / math.pi) * K + 0.5 * half * half * wwT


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
    """Poses [..., 7] (x y z qx qy qz qw) from positions and rotation matrices; the quaternion
    sign is fixed to qw >= 0 (as `nrio.lsq.core.matrix_to_quat`'s)."""
    q = roma.rotmat_to_unitquat(R)
    return torch.cat([p, torch.where(q[..., 3:] < 0, -q, q)], dim=-1)


def level_with_gravity(R: Tensor, f_b: Tensor) -> Tensor:
    """Roll and pitch from the accelerometer, yaw kept: the IMU's coarse alignment.

    Args:
        R: [..., 3, 3] orientations (B -> W) whose yaw is kept (e.g. the ULS solution).
        f_b: [..., 3] mean specific force in B over a short, low-dynamics interval (at rest it
            is gravity's reaction, pointing up: ``f_b = R^T (0, 0, g)``).

    Returns:
        [..., 3, 3] the orientation whose body vector ``f_b`` points up in W and whose heading
        (yaw of the x axis) is that of ``R``. Where ``f_b`` is zero, ``R`` is returned.
    """
    norm = f_b.norm(dim=-1, keepdim=True)
    u = f_b / norm.clamp_min(1e-9)
    up = torch.zeros_like(u)
    up[..., 2] = 1.0
    tilt = rotvec_to_rotmat(_rotvec_between(u, up))  # takes u (in B) to up
    yaw = yaw_of(R) - yaw_of(tilt)
    out = yaw_rotmat(yaw) @ tilt
    return torch.where(norm[..., None] > 1e-6, out, R)


def _rotvec_between(a: Tensor, b: Tensor) -> Tensor:
    """Rotation vector of the smallest rotation taking unit vector a to unit vector b."""
    axis = torch.cross(a, b, dim=-1)
    s = axis.norm(dim=-1, keepdim=True)
    c = (a * b).sum(-1, keepdim=True)
    angle = torch.atan2(s, c)
    return torch.where(s > 1e-12, axis / s.clamp_min(1e-12) * angle, torch.zeros_like(axis))
