"""Cramér-Rao lower bound of the position from multi-tag UWB ranges (plain torch, batched).

For ranges d_ij = |R t_i + p - a_j| + e_ij with independent e_ij ~ N(0, sigma_ij^2), the Fisher
information of the pose is F = H^T R^-1 H, with H the Jacobian of the ranges with respect to the
unknowns of the ULS solver (`nrio.lsq.uls`): position and a right rotation perturbation
(R exp([theta]x)) for the full pose, or x, y and yaw at a known height for planar bodies. The
bound on the position RMSE of any unbiased estimator is sqrt(tr([F^-1]_pos)).
"""

from __future__ import annotations

import roma
import torch
from torch import Tensor


def position_crlb(
    anchors_w,
    tags_b,
    pose,
    sigma,
    mask=None,
    planar: bool = False,
) -> Tensor:
    """Position CRLB (m) per frame, with the orientation (or yaw) unknown too.

    Args:
        anchors_w: [A, 3] anchor positions in W.
        tags_b: [M, 3] tag lever arms in B.
        pose: [T, 7] (or [7]) true poses x y z qx qy qz qw of B in W.
        sigma: range noise std (m): a scalar or anything broadcastable to [T, M, A].
        mask: [T, M, A] bool, the ranges measured (default: all).
        planar: unknowns x, y, yaw (the height is known; the bound covers x and y).

    Returns:
        [T] (or a scalar for a single pose) sqrt of the trace of the position block of
        (H^T R^-1 H)^-1; ``inf`` where the information matrix is singular.
    """
    anchors = torch.as_tensor(anchors_w, dtype=torch.float64)
    tags = torch.as_tensor(tags_b, dtype=torch.float64)
    pose = torch.as_tensor(pose, dtype=torch.float64)
    single = pose.dim() == 1
    pose = pose.reshape(-1, 7)
    T, M, A = pose.shape[0], tags.shape[0], anchors.shape[0]
    R = roma.unitquat_to_rotmat(pose[:, 3:7])  # [T, 3, 3]
    lever_w = torch.einsum("tij,mj->tmi", R, tags)  # [T, M, 3]
    diff = pose[:, None, None, :3] + lever_w[:, :, None] - anchors  # [T, M, A, 3]
    u = diff / diff.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # d range / d tag position
    if planar:
        # d q / d yaw = e_z x (R t): the lever arm turning about the vertical.
        d_yaw = u[..., 0] * -lever_w[:, :, None, 1] + u[..., 1] * lever_w[:, :, None, 0]
        J = torch.cat([u[..., :2], d_yaw[..., None]], dim=-1)  # [T, M, A, 3]
        n_pos = 2
    else:
        # d q / d theta for q = p + R exp([theta]x) t is -R [t]x, so d r / d theta = t x (R^T u).
        u_b = torch.einsum("tji,tmaj->tmai", R, u)
        J = torch.cat([u, torch.cross(tags[None, :, None].expand_as(u_b), u_b, dim=-1)], dim=-1)
        n_pos = 3
    sigma = torch.as_tensor(sigma, dtype=torch.float64).expand(T, M, A)
    w = 1.0 / sigma**2
    if mask is not None:
        w = w * torch.as_tensor(mask, dtype=torch.bool).reshape(T, M, A)
    F = torch.einsum("tmai,tma,tmaj->tij", J, w, J)  # [T, P, P]
    # Equilibrate so that the singularity test does not depend on units or the noise level.
    s = F.diagonal(dim1=-2, dim2=-1).clamp_min(1e-300).rsqrt()
    L, info = torch.linalg.cholesky_ex(F * s[:, :, None] * s[:, None, :])
    cov = torch.cholesky_inverse(L) * s[:, :, None] * s[:, None, :]
    bound = cov.diagonal(dim1=-2, dim2=-1)[:, :n_pos].sum(-1).clamp_min(0).sqrt()
    bad = (info != 0) | (L.diagonal(dim1=-2, dim2=-1).amin(-1) < 1e-7) | ~torch.isfinite(bound)
    bound = torch.where(bad, torch.full_like(bound, float("inf")), bound)
    return bound[0] if single else bound
