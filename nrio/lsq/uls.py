"""ULS: batched least-squares pose from multi-tag UWB ranges (the paper's Ceres baseline).

All frames of a sequence are solved at once in torch: a closed-form linear initialisation
(per-tag multilateration, then a rigid fit of the tags' body positions onto them) followed by
Levenberg-Marquardt with analytic Jacobians. No Python loop runs over frames.

Unknowns: 6-DoF (position in W and a rotation, updated on the right by a rotation vector) or,
for planar sequences, x, y and yaw at a known body height.

Residuals (per valid tag-anchor range d, tag position q in W, anchor a):
- ``squared``: ||q - a||^2 - d^2  (the paper's residual)
- ``range``:   ||q - a|| - d
optionally under a robust loss (``huber`` or ``cauchy`` with scale ``robust_scale``, applied by
iteratively reweighted least squares).

Frames that cannot be solved are flagged in `LSResult.status`, never returned silently wrong.
"""

from __future__ import annotations

from dataclasses import dataclass

import roma
import torch
from torch import Tensor

from nrio.geometry.frames import principal_frame

_DEBUG = False
STATUS_OK = 0
STATUS_TOO_FEW = 1  # fewer valid ranges than unknowns
STATUS_DEGENERATE = 2  # geometry leaves the pose unobservable (dilution of precision too high)
STATUS_NAMES = {STATUS_OK: "ok", STATUS_TOO_FEW: "too_few_ranges", STATUS_DEGENERATE: "degenerate"}
RESIDUALS = ("squared", "range")
ROBUST = (None, "huber", "cauchy")


@dataclass
class LSResult:
    """Solutions for T frames.

    Attributes:
        poses: [T, 7] x y z qx qy qz qw of B in W (finite everywhere; for flagged frames it is
            the initial guess, not a solution).
        status: [T] int8, one of STATUS_*; ``valid`` is ``status == STATUS_OK``.
        num_ranges: [T] valid ranges used per frame.
        cost: [T] final sum of squared (robustified) residuals.
        dop: [T] position dilution of precision sqrt(tr((J^T J)^-1)) of the range residual at
            the solution: the position RMSE per metre of range noise (CRLB with sigma = 1).
        iterations: LM iterations run.
    """

    poses: Tensor
    status: Tensor
    num_ranges: Tensor
    cost: Tensor
    dop: Tensor
    iterations: int

    @property
    def valid(self) -> Tensor:
        return self.status == STATUS_OK


# ------------------------------------------------------------------------- parameterisation
class _Pose6:
    """State: position p [T,3] and rotation R [T,3,3]; update [dp, dtheta] (right perturbation)."""

    dof = 6

    def __init__(self, p: Tensor, R: Tensor):
        self.p, self.R = p, R

    def tags(self, tags_b: Tensor) -> tuple[Tensor, Tensor]:
        """Tag positions q [T,M,3] in W and their Jacobian dq/dx [T,M,3,6]."""
        Rt = torch.einsum("tij,mj->tmi", self.R, tags_b)  # [T,M,3]
        q = Rt + self.p[:, None]
        T, M = q.shape[:2]
        J = q.new_zeros(T, M, 3, 6)
        J[..., :3] = torch.eye(3, dtype=q.dtype, device=q.device)
        # d(R exp(w) t)/dw = -R [t]x
        J[..., 3:] = -torch.einsum("tij,mjk->tmik", self.R, _skew(tags_b))
        return q, J

    def step(self, dx: Tensor, accept: Tensor) -> _Pose6:
        dR = roma.rotvec_to_rotmat(dx[:, 3:])
        a = accept[:, None]
        return _Pose6(
            torch.where(a, self.p + dx[:, :3], self.p),
            torch.where(a[..., None], self.R @ dR, self.R),
        )

    def poses(self) -> Tensor:
        return torch.cat([self.p, roma.rotmat_to_unitquat(self.R)], dim=-1)

    def take(self, idx: Tensor) -> _Pose6:
        return _Pose6(self.p[idx], self.R[idx])

    def put(self, idx: Tensor, other: _Pose6) -> None:
        self.p[idx], self.R[idx] = other.p, other.R


class _PosePlanar:
    """State: x, y, yaw [T,3] at a known height."""

    dof = 3

    def __init__(self, xyyaw: Tensor, height: float):
        self.x, self.height = xyyaw, height

    def tags(self, tags_b: Tensor) -> tuple[Tensor, Tensor]:
        c, s = torch.cos(self.x[:, 2:3]), torch.sin(self.x[:, 2:3])  # [T,1]
        tx, ty, tz = tags_b[:, 0], tags_b[:, 1], tags_b[:, 2]  # [M]
        qx = c * tx - s * ty + self.x[:, :1]
        qy = s * tx + c * ty + self.x[:, 1:2]
        qz = (tz + self.height).expand_as(qx)
        q = torch.stack([qx, qy, qz], dim=-1)  # [T,M,3]
        T, M = qx.shape
        J = q.new_zeros(T, M, 3, 3)
        J[..., 0, 0] = 1.0
        J[..., 1, 1] = 1.0
        J[..., 0, 2] = -s * tx - c * ty
        J[..., 1, 2] = c * tx - s * ty
        return q, J

    def step(self, dx: Tensor, accept: Tensor) -> _PosePlanar:
        return _PosePlanar(torch.where(accept[:, None], self.x + dx, self.x), self.height)

    def poses(self) -> Tensor:
        T = self.x.shape[0]
        z = self.x.new_full((T, 1), self.height)
        yaw = self.x[:, 2]
        zero = torch.zeros_like(yaw)
        quat = torch.stack([zero, zero, torch.sin(yaw / 2), torch.cos(yaw / 2)], dim=-1)
        return torch.cat([self.x[:, :2], z, quat], dim=-1)

    def take(self, idx: Tensor) -> _PosePlanar:
        return _PosePlanar(self.x[idx], self.height)

    def put(self, idx: Tensor, other: _PosePlanar) -> None:
        self.x[idx] = other.x


def _skew(v: Tensor) -> Tensor:
    """[..., 3] -> [..., 3, 3] cross-product matrices."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack(
        [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)], -2
    )


# ---------------------------------------------------------------------------- residuals
def _residuals(q, anchors, d, residual, with_jacobian=True):
    """Residuals r [T,M,A] and their derivatives dr/dq [T,M,A,3] w.r.t. the tag positions."""
    diff = q[:, :, None, :] - anchors[None, None]  # [T,M,A,3]
    # Explicit sums: torch.linalg.norm and einsum are several times slower on these shapes.
    dx, dy, dz = diff.unbind(-1)
    dist2 = dx * dx + dy * dy + dz * dz  # [T,M,A]
    if residual == "squared":
        r = dist2 - d * d
        return r, (2.0 * diff if with_jacobian else None)
    dist = dist2.sqrt().clamp_min(1e-9)
    return dist - d, (diff / dist[..., None] if with_jacobian else None)


def _normal_equations(Jq: Tensor, dr_dq: Tensor, r: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """H = J^T W J and g = J^T W r for J = dr/dq . dq/dx, without forming J.

    dq/dx (Jq [T,M,3,P]) depends on the tag only, so the anchors are reduced first into
    per-tag 3x3 blocks: H = sum_m Jq_m^T (sum_a w dr/dq dr/dq^T) Jq_m.
    """
    T, M, A, _ = dr_dq.shape
    Dw = dr_dq * w[..., None]
    G = torch.bmm(Dw.reshape(T * M, A, 3).transpose(1, 2), dr_dq.reshape(T * M, A, 3))
    G = G.reshape(T, M, 3, 3)
    gq = (Dw * r[..., None]).sum(2)  # [T,M,3]
    P = Jq.shape[-1]
    JqT = Jq.reshape(T, M * 3, P).transpose(1, 2)  # [T,P,3M]
    H = torch.bmm(JqT, torch.matmul(G, Jq).reshape(T, M * 3, P))
    g = torch.bmm(JqT, gq.reshape(T, M * 3, 1))[..., 0]
    return H, g


def _robust_weights(r: Tensor, robust: str | None, scale: float) -> tuple[Tensor, Tensor]:
    """IRLS weights (for the residuals) and the robust cost rho(r) per residual."""
    if robust is None:
        return torch.ones_like(r), r * r
    a = r.abs() / scale
    if robust == "huber":
        wgt = torch.where(a <= 1, torch.ones_like(a), 1.0 / a.clamp_min(1e-12))
        rho = torch.where(a <= 1, r**2, scale**2 * (2 * a - 1))
    else:  # cauchy
        wgt = 1.0 / (1.0 + a**2)
        rho = scale**2 * torch.log1p(a**2)
    return wgt, rho


# ---------------------------------------------------------------------- initialisation
def _linear_tag_positions(ranges, mask, anchors, tags_z=None):
    """Per-tag linear multilateration.

    With ``tags_z`` [M] (planar), unknowns (qx, qy, |q_xy|^2); otherwise (qx, qy, qz, |q|^2).
    Returns q [T,M,3] and per-tag usability [T,M].
    """
    w = mask.to(ranges.dtype)  # [T,M,A]
    if tags_z is not None:
        a_xy = anchors[:, :2]
        dz2 = (tags_z[:, None] - anchors[None, :, 2]) ** 2  # [M,A]
        rows = torch.cat([-2 * a_xy, torch.ones_like(a_xy[:, :1])], dim=-1)  # [A,3]
        b = ranges**2 - dz2[None] - (a_xy**2).sum(-1)  # [T,M,A]
        need = 3
    else:
        rows = torch.cat([-2 * anchors, torch.ones_like(anchors[:, :1])], dim=-1)  # [A,4]
        b = ranges**2 - (anchors**2).sum(-1)
        need = 4
    n = rows.shape[1]
    AtA = torch.einsum("tma,ai,aj->tmij", w, rows, rows)
    Atb = torch.einsum("tma,ai,tma->tmi", w, rows, b)
    # A small ridge keeps rank-deficient systems (e.g. coplanar anchors along z) solvable.
    scale = AtA.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1.0)[..., None, None]
    sol = torch.linalg.solve(AtA + 1e-9 * scale * torch.eye(n, dtype=AtA.dtype), Atb)
    usable = mask.sum(-1) >= need
    if tags_z is not None:
        q = torch.cat([sol[..., :2], tags_z[None, :, None].expand(*sol.shape[:2], 1)], dim=-1)
    else:
        q = sol[..., :3]
    return torch.where(usable[..., None], q, torch.zeros_like(q)), usable


def _linear_tag_positions_3d(ranges, mask, anchors, side, flat=0.05):
    """Per-tag 3-D multilateration in the anchors' principal frame.

    When the anchors are nearly coplanar (spread along the normal < ``flat`` metres) the
    out-of-plane coordinate is recovered from |q|^2 with the sign given by ``side``.
    """
    center, R, spread = principal_frame(anchors)
    a_f = (anchors - center) @ R  # anchors in the principal frame
    if spread[2] >= flat:
        q_f, usable = _linear_tag_positions(ranges, mask, a_f)
    else:
        M = ranges.shape[1]
        zeros = torch.zeros(M, dtype=ranges.dtype)
        q_f, usable = _linear_tag_positions(ranges, mask, a_f, tags_z=zeros)
        # Unknown s = |q_xy|^2 + h^2 was solved in place of |q_xy|^2: recover h.
        w = mask.to(ranges.dtype)
        s = _linear_s(ranges, w, a_f, q_f)
        h = side * (s - (q_f[..., :2] ** 2).sum(-1)).clamp_min(0).sqrt()
        q_f = torch.cat([q_f[..., :2], h[..., None]], dim=-1)
    return q_f @ R.T + center, usable


def _linear_s(ranges, w, a_f, q_f):
    """Mean over anchors of d^2 - |a|^2 + 2 a.q: the estimate of |q|^2 implied by each range."""
    a_xy = a_f[:, :2]
    est = ranges**2 - (a_f**2).sum(-1) + 2 * torch.einsum("ak,tmk->tma", a_xy, q_f[..., :2])
    return (w * est).sum(-1) / w.sum(-1).clamp_min(1)


def _initial_state(ranges, mask, anchors, tags_b, planar, height, init, side):
    T = ranges.shape[0]
    dtype = ranges.dtype
    centroid = anchors.mean(0)
    if planar:
        q, usable = _linear_tag_positions(ranges, mask, anchors, tags_b[:, 2] + height)
        w = usable.to(dtype)  # [T,M]
        wsum = w.sum(-1, keepdim=True).clamp_min(1e-12)
        q_c = (w[..., None] * q[..., :2]).sum(1) / wsum  # [T,2]
        t_c = (w @ tags_b[:, :2]) / wsum
        qd = q[..., :2] - q_c[:, None]
        td = tags_b[None, :, :2] - t_c[:, None]
        cross = (w * (td[..., 0] * qd[..., 1] - td[..., 1] * qd[..., 0])).sum(-1)
        dot = (w * (td * qd).sum(-1)).sum(-1)
        yaw = torch.where(w.sum(-1) >= 2, torch.atan2(cross, dot), torch.zeros_like(cross))
        c, s = torch.cos(yaw), torch.sin(yaw)
        rot_tc = torch.stack([c * t_c[:, 0] - s * t_c[:, 1], s * t_c[:, 0] + c * t_c[:, 1]], -1)
        xy = q_c - rot_tc
        any_tag = w.sum(-1) > 0
        xy = torch.where(any_tag[:, None], xy, centroid[:2].expand(T, 2))
        x0 = torch.cat([xy, yaw[:, None]], dim=-1)
        if init is not None:
            init_yaw = 2 * torch.atan2(init[:, 5], init[:, 6])
            given = torch.cat([init[:, :2], init_yaw[:, None]], dim=-1)
            x0 = torch.where(torch.isfinite(given).all(-1, keepdim=True), given, x0)
        return _PosePlanar(x0, height)
    q, usable = _linear_tag_positions_3d(ranges, mask, anchors, side)
    w = usable.to(dtype)
    n_tags = w.sum(-1)
    R, p = roma.rigid_points_registration(
        tags_b.expand(T, -1, -1), q, weights=w + 1e-12 * (n_tags[:, None] == 0)
    )
    eye = torch.eye(3, dtype=dtype).expand(T, 3, 3)
    R = torch.where((n_tags >= 3)[:, None, None], R, eye)
    # With fewer than 3 tags the rotation is unknown: keep identity, put the body on the tags.
    q_mean = (w[..., None] * q).sum(1) / n_tags.clamp_min(1)[:, None]
    p_few = q_mean - torch.einsum("tij,mj->ti", R, (w[..., None] * tags_b).sum(1)) / n_tags.clamp_min(1)[:, None]
    p = torch.where((n_tags >= 3)[:, None], p, p_few)
    p = torch.where((n_tags > 0)[:, None], p, centroid.expand(T, 3))
    if init is not None:
        ok = torch.isfinite(init).all(-1)
        p = torch.where(ok[:, None], init[:, :3], p)
        R = torch.where(ok[:, None, None], roma.unitquat_to_rotmat(init[:, 3:7]), R)
    return _Pose6(p, R)


# ------------------------------------------------------------------------------ solver
@torch.no_grad()
def solve_poses(
    ranges: Tensor,
    mask: Tensor,
    anchors_w: Tensor,
    tags_b: Tensor,
    *,
    planar: bool = False,
    height: float | None = None,
    residual: str = "squared",
    robust: str | None = None,
    robust_scale: float = 0.1,
    init: Tensor | None = None,
    max_iters: int = 30,
    tol: float = 1e-8,
    step_tol: float = 1e-5,
    max_dop: float = 100.0,
    side: float = -1.0,
    dtype: torch.dtype = torch.float64,
) -> LSResult:
    """Solve the body pose of every frame from its ranges.

    Args:
        ranges: [T, M, A] ranges in metres (ignored where ``mask`` is False).
        mask: [T, M, A] validity.
        anchors_w: [A, 3] anchor positions in W.
        tags_b: [M, 3] tag lever arms in B.
        planar: solve x, y, yaw at body height ``height`` instead of 6-DoF.
        residual: ``"squared"`` or ``"range"``.
        robust: None, ``"huber"`` or ``"cauchy"``; ``robust_scale`` in the residual's units
            (m^2 for squared, m for range).
        init: optional [T, 7] initial poses (rows with NaN fall back to the linear init).
        max_iters: LM iterations at most.
        tol: a frame has converged when its relative cost decrease falls below this ...
        step_tol: ... or its largest update (metres, radians) falls below this.
        max_dop: frames whose dilution of precision exceeds this are flagged degenerate.
        side: for coplanar anchors (6-DoF), the side of their plane on which the linear
            initialisation puts the tags: -1 below (the normal points up in W), +1 above.
            Ranges alone cannot tell the two mirror solutions apart.
        dtype: compute precision; float32 is about twice as fast and still sub-millimetre
            on ranges of tens of metres.
    """
    if residual not in RESIDUALS:
        raise ValueError(f"unknown residual {residual!r}; choose one of {RESIDUALS}")
    if robust not in ROBUST:
        raise ValueError(f"unknown robust loss {robust!r}; choose one of {ROBUST}")
    if planar and height is None:
        raise ValueError("planar solving needs the body height")
    ranges, anchors, tags_b = (x.to(dtype) for x in (ranges, anchors_w, tags_b))
    mask = mask.bool() & torch.isfinite(ranges) & (ranges > 0)
    ranges = torch.where(mask, ranges, torch.zeros_like(ranges))
    if init is not None:
        init = init.to(dtype)
    T = ranges.shape[0]
    state = _initial_state(ranges, mask, anchors, tags_b, planar, height, init, side)
    P = state.dof
    w_mask = mask.to(dtype)
    n_ranges = mask.flatten(1).sum(-1)

    def cost_of(st, d, wm):
        r, _ = _residuals(st.tags(tags_b)[0], anchors, d, residual, with_jacobian=False)
        return (_robust_weights(r, robust, robust_scale)[1] * wm).flatten(1).sum(-1)

    cost_out = torch.zeros(T, dtype=dtype)
    # The active set shrinks as frames converge, so late iterations touch only a few frames.
    idx = torch.arange(T)
    d, wm, st = ranges, w_mask, state.take(idx)
    cost = cost_of(st, d, wm)
    lam = torch.full((T,), 1e-3, dtype=dtype)
    nu = torch.full((T,), 2.0, dtype=dtype)
    eye = torch.eye(P, dtype=dtype)
    it = 0
    for it in range(1, max_iters + 1):
        q, Jq = st.tags(tags_b)
        r, dr_dq = _residuals(q, anchors, d, residual)
        wgt = _robust_weights(r, robust, robust_scale)[0] * wm
        H, g = _normal_equations(Jq, dr_dq, r, wgt)
        diag = H.diagonal(dim1=-2, dim2=-1).clamp_min(1e-12)
        dx = torch.linalg.solve(H + lam[:, None, None] * torch.diag_embed(diag) + 1e-12 * eye, -g)
        cand = st.step(dx, torch.ones(len(idx), dtype=torch.bool))
        cost2 = cost_of(cand, d, wm)
        better = torch.isfinite(cost2) & (cost2 < cost)
        rel = (cost - cost2) / cost.clamp_min(1e-30)
        # Nielsen's damping update from the gain ratio (actual / predicted cost decrease).
        predicted = -(2 * (g * dx).sum(-1) + (dx * (H @ dx[..., None])[..., 0]).sum(-1))
        rho = (cost - cost2) / predicted.clamp_min(1e-300)
        st = st.step(dx, better)
        cost = torch.where(better, cost2, cost)
        shrink = torch.clamp(1 - (2 * rho - 1) ** 3, min=1 / 3)
        lam = torch.where(better, lam * shrink, lam * nu).clamp(1e-12, 1e9)
        nu = torch.where(better, torch.full_like(nu, 2.0), nu * 2)
        # Converged: the proposed step is negligible, or an accepted step barely lowered the cost.
        done = (dx.abs().amax(-1) < step_tol) | (better & (rel < tol)) | (lam >= 1e9)
        if it == max_iters:
            done = torch.ones_like(done)
        if _DEBUG:
            print(f"iteration {it}: {len(idx)} active, {int(done.sum())} done")
        if bool(done.any()):
            state.put(idx[done], st.take(done))
            cost_out[idx[done]] = cost[done]
            keep = ~done
            if not bool(keep.any()):
                break
            idx, d, wm, st = idx[keep], d[keep], wm[keep], st.take(keep)
            cost, lam, nu = cost[keep], lam[keep], nu[keep]
    dop = _dop(state, tags_b, anchors, w_mask)
    status = torch.full((T,), STATUS_OK, dtype=torch.int8)
    status[~(dop <= max_dop)] = STATUS_DEGENERATE
    status[n_ranges < P] = STATUS_TOO_FEW
    return LSResult(state.poses(), status, n_ranges, cost_out, dop, it)


def _dop(state, tags_b: Tensor, anchors: Tensor, w_mask: Tensor) -> Tensor:
    """Position dilution of precision of the range residual at ``state`` (inf if singular)."""
    q, Jq = state.tags(tags_b)
    r, dr_dq = _residuals(q, anchors, torch.zeros_like(w_mask), "range")
    H, _ = _normal_equations(Jq, dr_dq, r, w_mask)
    n_pos = 3 if state.dof == 6 else 2
    # Equilibrate before the Cholesky test so that the threshold is scale-free.
    s = H.diagonal(dim1=-2, dim2=-1).clamp_min(1e-30).rsqrt()
    Hs = H * s[:, :, None] * s[:, None, :]
    L, info = torch.linalg.cholesky_ex(Hs + 1e-12 * torch.eye(H.shape[-1], dtype=H.dtype))
    Hinv = torch.cholesky_inverse(L) * s[:, :, None] * s[:, None, :]
    dop = Hinv.diagonal(dim1=-2, dim2=-1)[:, :n_pos].sum(-1).clamp_min(0).sqrt()
    bad = (info != 0) | ~torch.isfinite(dop) | (L.diagonal(dim1=-2, dim2=-1).amin(-1) < 1e-5)
    return torch.where(bad, torch.full_like(dop, float("inf")), dop)
