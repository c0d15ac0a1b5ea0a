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


def filter_position_bound(
    anchors_w,
    tags_b,
    pose,
    t,
    sigma,
    mask=None,
    *,
    accel_noise_density: float,
    accel_bias_random_walk: float = 0.0,
    accel_bias_init: float = 0.0,
    prior_pos_std=(1.0, 1.0, 1.0),
    prior_vel_std: float = 0.1,
    pair_bias_std: float = 0.0,
) -> Tensor:
    """Per-axis position bound (m) of a causal estimator fusing the ranges with an IMU.

    The covariance of a Kalman filter run along the true trajectory, i.e. the posterior
    Cramér-Rao bound of the linearised problem: at step k it bounds the mean squared error of
    any estimator that uses the ranges up to k and the accelerometer. It is optimistic in every
    respect that would be hard to model, so that it stays a lower bound: the orientation, the
    gravity and the anchors are known, the range noise is the Gaussian ``sigma`` alone (no NLOS
    nor multipath), the accelerometer's white noise (``accel_noise_density``, m/s^2/sqrt(Hz)),
    its bias random walk and turn-on bias are the only motion uncertainty. State: position,
    velocity and accelerometer bias in W, plus one constant bias per tag-anchor pair with prior
    std ``pair_bias_std`` when it is positive (0: the pair biases are known, as an estimator
    trained on the same installation can learn them).

    Args:
        anchors_w: [A, 3]; tags_b: [M, 3]; pose: [T, 7] true poses at the range steps.
        t: [T] step times (s), increasing.
        sigma: range noise std, broadcastable to [T, M, A]; mask: [T, M, A] bool (default all).
        prior_pos_std: [3] std of the start position (what the estimator knows before the
            first range: e.g. the spread of the flights' heights); prior_vel_std: m/s.

    Returns:
        [T, 3] std bound of x, y, z after the update of each step.
    """
    f64 = torch.float64
    anchors = torch.as_tensor(anchors_w, dtype=f64)
    tags = torch.as_tensor(tags_b, dtype=f64)
    pose = torch.as_tensor(pose, dtype=f64).reshape(-1, 7)
    t = torch.as_tensor(t, dtype=f64).reshape(-1)
    T, M, A = pose.shape[0], tags.shape[0], anchors.shape[0]
    if t.shape[0] != T:
        raise ValueError(f"t has {t.shape[0]} steps, pose {T}")
    if T > 1 and not bool((t.diff() > 0).all()):
        raise ValueError("t must be strictly increasing")
    if accel_noise_density <= 0:
        raise ValueError("accel_noise_density must be > 0")
    R = roma.unitquat_to_rotmat(pose[:, 3:7])
    diff = pose[:, None, None, :3] + torch.einsum("tij,mj->tmi", R, tags)[:, :, None] - anchors
    u = diff / diff.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # [T, M, A, 3]
    w = 1.0 / torch.as_tensor(sigma, dtype=f64).expand(T, M, A) ** 2
    if mask is not None:
        w = w * torch.as_tensor(mask, dtype=torch.bool).reshape(T, M, A)
    nb = M * A if pair_bias_std > 0 else 0
    n = 9 + nb
    eye3 = torch.eye(3, dtype=f64)
    prior = torch.cat(
        [
            torch.as_tensor(prior_pos_std, dtype=f64).reshape(3),
            torch.full((3,), prior_vel_std, dtype=f64),
            torch.full((3,), max(accel_bias_init, 1e-9), dtype=f64),
            torch.full((nb,), pair_bias_std, dtype=f64),
        ]
    )
    P = torch.diag(prior**2)
    out = torch.empty(T, 3, dtype=f64)
    qa, qb = accel_noise_density**2, accel_bias_random_walk**2
    for k in range(T):
        if k:
            dt = float(t[k] - t[k - 1])
            F = torch.eye(n, dtype=f64)
            F[0:3, 3:6] = dt * eye3
            F[0:3, 6:9] = -0.5 * dt**2 * eye3
            F[3:6, 6:9] = -dt * eye3
            P = F @ P @ F.T
            P[0:3, 0:3] += qa * dt**3 / 3 * eye3
            P[0:3, 3:6] += qa * dt**2 / 2 * eye3
            P[3:6, 0:3] += qa * dt**2 / 2 * eye3
            P[3:6, 3:6] += qa * dt * eye3
            P[6:9, 6:9] += qb * dt * eye3
        wk = w[k].reshape(-1)
        on = wk > 0
        if on.any():
            H = torch.zeros(int(on.sum()), n, dtype=f64)
            H[:, 0:3] = u[k].reshape(-1, 3)[on]
            if nb:
                H[torch.arange(H.shape[0]), 9 + torch.nonzero(on).reshape(-1)] = 1.0
            # information form: P <- (P^-1 + H^T W H)^-1, through a Cholesky factor of P^-1
            info = torch.cholesky_inverse(torch.linalg.cholesky(P)) + H.T @ (wk[on, None] * H)
            P = torch.cholesky_inverse(torch.linalg.cholesky(info))
            P = 0.5 * (P + P.T)
        out[k] = P.diagonal()[0:3].clamp_min(0).sqrt()
    return out
