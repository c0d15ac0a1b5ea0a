"""ULS: batched least-squares pose from multi-tag UWB ranges (the paper's Ceres baseline).

All frames of a sequence are solved at once in torch: a closed-form linear initialisation
(per-tag multilateration, then a rigid fit of the tags' body positions onto them) followed by
Levenberg-Marquardt with analytic Jacobians. No Python loop runs over frames.

Unknowns: 6-DoF (position in W and a rotation, updated on the right by a rotation vector) or,
for planar sequences, x, y and yaw at a known body height. Where the tags cannot fix the
rotation (one tag, or all tags within `TAG_LINE_TOL` of a line; planar: of one point), only the
position is solved (3 unknowns; 2 when planar) at a fixed rotation (the initial pose's, else
identity), and `LSResult.rotation` is False: the returned rotation is no estimate.

Residuals (per valid tag-anchor range d, tag position q in W, anchor a):
- ``squared``: ||q - a||^2 - d^2  (the paper's residual)
- ``range``:   ||q - a|| - d
optionally under a robust loss (``huber`` or ``cauchy`` with scale ``robust_scale``, applied by
iteratively reweighted least squares).

Steps: Gauss-Newton damped by Levenberg-Marquardt; for the squared residual without robust loss
the exact Hessian (`_newton_terms`) wherever its damped form is positive definite: that
residual is large (m^2) wherever ranges are biased, and Gauss-Newton then converges linearly,
stopping up to 10 % above the minimum cost on the tunnel flights within its 30 iterations.

Frames that cannot be solved are flagged in `LSResult.status`, never returned silently wrong.

Coplanar anchors (6-DoF): the ranges cannot tell a pose from its mirror image through the
anchors' plane. Every frame is then solved a second time, from its first solution reflected
through that plane, and `resolve_mirror` keeps the image that explains the ranges clearly
better; when neither does,
the frame is flagged ``mirror_ambiguous``, unless a ``side`` prior (the body moves below / above
the anchors) picks one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import roma
import torch
from torch import Tensor

from nrio.geometry.nominal import anchor_plane

STATUS_OK = 0
STATUS_TOO_FEW = 1  # fewer valid ranges than unknowns
STATUS_DEGENERATE = 2  # geometry leaves the pose unobservable (dilution of precision too high)
STATUS_INCONSISTENT = 3  # the solution does not explain its ranges (diverged or outliers)
STATUS_AMBIGUOUS = 4  # coplanar anchors: the pose and its mirror image explain the ranges equally
STATUS_NAMES = {
    STATUS_OK: "ok",
    STATUS_TOO_FEW: "too_few_ranges",
    STATUS_DEGENERATE: "degenerate",
    STATUS_INCONSISTENT: "inconsistent",
    STATUS_AMBIGUOUS: "mirror_ambiguous",
}
LM_DAMPING0 = 1e-3  # initial Levenberg-Marquardt damping, relative to diag(J^T J)
MIRROR_SIGMA_FLOOR = 0.01  # m: the smallest range noise the mirror test assumes
MIRROR_THRESHOLD = 10.83  # cost gap (in residual variances) of a clear winner: chi2(1) at 0.999
MIRROR_TOL = 0.05  # m: mirror solutions whose tags lie closer than this are one solution
TAG_LINE_TOL = 0.03  # m: tags all closer than this to one line (planar: point) fix no rotation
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
        rotation: whether the rotation was solved; False: position only (the tags cannot fix
            it, `rotation_observable`), and the poses' rotation is the initial one.
    """

    poses: Tensor
    status: Tensor
    num_ranges: Tensor
    cost: Tensor
    dop: Tensor
    iterations: int
    rotation: bool = True

    @property
    def valid(self) -> Tensor:
        return self.status == STATUS_OK


def check_options(residual: str, robust: str | None, planar: bool, height: float | None) -> None:
    """Raise ValueError, naming the option, for an unknown residual or robust loss."""
    if residual not in RESIDUALS:
        raise ValueError(f"unknown residual {residual!r}; choose one of {RESIDUALS}")
    if robust not in ROBUST:
        raise ValueError(f"unknown robust loss {robust!r}; choose one of {ROBUST}")
    if planar and height is None:
        raise ValueError("planar solving needs the body height")


def check_min_anchors(min_anchors) -> None:
    """Raise ValueError, naming the option, unless ``min_anchors`` is an integer >= 0."""
    if isinstance(min_anchors, bool) or not isinstance(min_anchors, int) or min_anchors < 0:
        raise ValueError(f"min_anchors must be an integer >= 0, not {min_anchors!r}")


# ------------------------------------------------------------------------- parameterisation
class _Pose6:
    """State: position p [T,3] and rotation R [T,3,3]; update [dp, dtheta] (right perturbation)."""

    dof = 6
    pos_dof = 3

    def __init__(self, p: Tensor, R: Tensor):
        self.p, self.R = p, R
        self.dtype = p.dtype

    def __len__(self) -> int:
        return len(self.p)

    def tags_soa(self, tags_b: Tensor) -> tuple[Tensor, Tensor]:
        """Tag positions q [3,T,M] in W and their Jacobian dq/dx [3,6,T,M], components first."""
        R = self.R.permute(1, 2, 0)[..., None]  # [3,3,T,1]
        t = tags_b.T[:, None, :]  # [3,1,M]
        q = (R * t[None]).sum(1) + self.p.T[..., None]  # [3,T,M]
        T, M = q.shape[1:]
        J = q.new_zeros(3, 6, T, M)
        for i in range(3):
            J[i, i] = 1.0
        # d(R exp(w) t)/dw = -R [t]x
        J[:, 3:] = -(R[:, :, None] * _skew(tags_b).permute(1, 2, 0)[None, :, :, None, :]).sum(1)
        return q, J

    def curvature_soa(self, tags_b: Tensor, gq: Tensor) -> Tensor:
        """[T,6,6] sum over tags of gq . d2q/dx2, gq [3,T,M] the cost gradient at each tag.

        d2(R exp(w) t)/dw_i dw_j at w = 0 is R (e_j t_i + e_i t_j) / 2 - R t delta_ij, so with
        u = R^T gq the rotation block is sum_m (t u^T + u t^T) / 2 - (u . t) I.
        """
        u = torch.einsum("tki,ktm->tmi", self.R, gq)  # [T,M,3] in B
        tu = torch.einsum("mi,tmj->tij", tags_b, u)  # [T,3,3]
        C = u.new_zeros(len(u), 6, 6)
        ut = torch.einsum("tmi,mi->t", u, tags_b)
        C[:, 3:, 3:] = 0.5 * (tu + tu.transpose(1, 2)) - ut[:, None, None] * torch.eye(
            3, dtype=u.dtype
        )
        return C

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
        return type(self)(self.p[idx], self.R[idx])

    def put(self, idx: Tensor, other: _Pose6) -> None:
        self.p[idx], self.R[idx] = other.p, other.R


class _PosePlanar:
    """State: x, y, yaw [T,3] at a known height."""

    dof = 3
    pos_dof = 2

    def __init__(self, xyyaw: Tensor, height: float):
        self.x, self.height = xyyaw, height
        self.dtype = xyyaw.dtype

    def __len__(self) -> int:
        return len(self.x)

    def tags_soa(self, tags_b: Tensor) -> tuple[Tensor, Tensor]:
        """Tag positions q [3,T,M] in W and their Jacobian dq/dx [3,3,T,M], components first."""
        c, s = torch.cos(self.x[:, 2:3]), torch.sin(self.x[:, 2:3])  # [T,1]
        tx, ty, tz = tags_b[:, 0], tags_b[:, 1], tags_b[:, 2]  # [M]
        qx = c * tx - s * ty + self.x[:, :1]
        qy = s * tx + c * ty + self.x[:, 1:2]
        qz = (tz + self.height).expand_as(qx)
        T, M = qx.shape
        J = qx.new_zeros(3, 3, T, M)
        J[0, 0] = 1.0
        J[1, 1] = 1.0
        J[0, 2] = -s * tx - c * ty
        J[1, 2] = c * tx - s * ty
        return torch.stack([qx, qy, qz]), J

    def curvature_soa(self, tags_b: Tensor, gq: Tensor) -> Tensor:
        """[T,3,3] sum over tags of gq . d2q/dx2: only yaw-yaw, d2q_xy/dyaw2 = -R(yaw) t_xy."""
        c, s = torch.cos(self.x[:, 2:3]), torch.sin(self.x[:, 2:3])  # [T,1]
        tx, ty = tags_b[:, 0], tags_b[:, 1]
        C = self.x.new_zeros(len(self.x), 3, 3)
        C[:, 2, 2] = -(gq[0] * (c * tx - s * ty) + gq[1] * (s * tx + c * ty)).sum(-1)
        return C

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
        return type(self)(self.x[idx], self.height)

    def put(self, idx: Tensor, other: _PosePlanar) -> None:
        self.x[idx] = other.x


class _Position(_Pose6):
    """State: position p [T,3] at a fixed rotation R (not solved); update dp."""

    dof = 3

    def tags_soa(self, tags_b: Tensor) -> tuple[Tensor, Tensor]:
        q, J = super().tags_soa(tags_b)
        return q, J[:, :3]

    def curvature_soa(self, tags_b: Tensor, gq: Tensor) -> Tensor:
        return gq.new_zeros(gq.shape[1], 3, 3)  # q is linear in p

    def step(self, dx: Tensor, accept: Tensor) -> _Position:
        return _Position(torch.where(accept[:, None], self.p + dx, self.p), self.R)


class _PositionPlanar(_PosePlanar):
    """State: x, y [T,2] at a known height and a fixed yaw (not solved); update dx, dy."""

    dof = 2

    def tags_soa(self, tags_b: Tensor) -> tuple[Tensor, Tensor]:
        q, J = super().tags_soa(tags_b)
        return q, J[:, :2]

    def curvature_soa(self, tags_b: Tensor, gq: Tensor) -> Tensor:
        return gq.new_zeros(gq.shape[1], 2, 2)

    def step(self, dx: Tensor, accept: Tensor) -> _PositionPlanar:
        xy = torch.where(accept[:, None], self.x[:, :2] + dx, self.x[:, :2])
        return _PositionPlanar(torch.cat([xy, self.x[:, 2:]], dim=-1), self.height)


def rotation_observable(tags_b, planar: bool, tol: float | None = None) -> bool:
    """Whether ranges from the tags ``tags_b`` [M, 3] (lever arms in B) can fix the rotation.

    6-DoF: the tags must not all lie within ``tol`` of one line (one or two tags never fix it);
    planar (yaw only): their horizontal positions must not all lie within ``tol`` of one point.
    """
    tol = TAG_LINE_TOL if tol is None else tol
    t = np.asarray(tags_b, dtype=np.float64).reshape(-1, 3)
    if planar:
        xy = t[:, :2] - t[:, :2].mean(0)
        return bool(len(t) >= 2 and np.linalg.norm(xy, axis=1).max() >= tol)
    if len(t) < 3:
        return False
    c = t - t.mean(0)
    axis = np.linalg.svd(c, full_matrices=False)[2][0]
    off_line = c - np.outer(c @ axis, axis)
    return bool(np.linalg.norm(off_line, axis=1).max() >= tol)


def _skew(v: Tensor) -> Tensor:
    """[..., 3] -> [..., 3, 3] cross-product matrices."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack(
        [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)], -2
    )


# ---------------------------------------------------------------------------- residuals
def _residuals(q: Tensor, anchors: Tensor, d: Tensor, residual: str, with_jacobian: bool = True):
    """Residuals r [T,M,A] and dr/dq [3,T,M,A] for tag positions q [3,T,M] (components first)."""
    diff = q[..., None] - anchors.T[:, None, None, :]  # [3,T,M,A]
    dist2 = diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]
    if residual == "squared":
        return dist2 - d * d, (2.0 * diff if with_jacobian else None)
    dist = dist2.sqrt().clamp_min(1e-9)
    return dist - d, (diff / dist if with_jacobian else None)


def _tag_blocks(dr_dq: Tensor, r: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """Per-tag sums over anchors: G = sum w dr/dq dr/dq^T [3,3,T,M], gq = sum w r dr/dq [3,T,M]."""
    Dw = dr_dq * w
    G = dr_dq.new_empty(3, 3, *r.shape[:2])
    for i in range(3):
        for j in range(i, 3):  # symmetric: 6 of the 9 sums
            G[i, j] = (Dw[i] * dr_dq[j]).sum(-1)
            G[j, i] = G[i, j]
    return G, (Dw * r).sum(-1)


def _assemble_soa(Jq: Tensor, G: Tensor, gq: Tensor) -> tuple[Tensor, Tensor]:
    """H = J^T W J [T,P,P] and g = J^T W r [T,P] from Jq = dq/dx [3,P,T,M] and per-tag blocks.

    Explicit loops over the (at most 6) parameters: each op then runs on contiguous [T, M]
    arrays, about 3x faster than broadcasting over small leading dimensions.
    """
    P = Jq.shape[1]
    # dq/dx depends on the tag only, so the anchors were reduced first (`_tag_blocks`):
    # H = sum_m Jq_m^T G_m Jq_m and g = sum_m Jq_m^T gq_m, without ever forming dr/dx.
    GJ = [
        [G[i, 0] * Jq[0, c] + G[i, 1] * Jq[1, c] + G[i, 2] * Jq[2, c] for c in range(P)]
        for i in range(3)
    ]
    H = Jq.new_empty(Jq.shape[2], P, P)
    for a in range(P):
        for b in range(a, P):
            h = (Jq[0, a] * GJ[0][b] + Jq[1, a] * GJ[1][b] + Jq[2, a] * GJ[2][b]).sum(-1)
            H[:, a, b] = h
            H[:, b, a] = h
    g = torch.stack(
        [(Jq[0, a] * gq[0] + Jq[1, a] * gq[1] + Jq[2, a] * gq[2]).sum(-1) for a in range(P)], -1
    )
    return H, g


def _newton_terms(st, Jq: Tensor, tags_b: Tensor, sum_r: Tensor, gq: Tensor) -> Tensor:
    """[T,P,P] what Newton adds to J^T W J for the squared residual r = |q - a|^2 - d^2:
    sum_a w r d2r/dx2 = Jq^T (2 sum_a w r) Jq + gq . d2q/dx2 per tag (``sum_r`` [T,M], ``gq``
    [3,T,M] = sum_a w r dr/dq). Its residuals are large (metres squared) wherever ranges are
    biased, and Gauss-Newton alone then converges linearly and stops early (up to 10 % above the
    minimum cost on the tunnel flights); with these terms the steps are Newton's."""
    P = Jq.shape[1]
    s2 = 2 * sum_r
    C = st.curvature_soa(tags_b, gq)
    for a in range(P):
        for b in range(a, P):
            h = (s2 * (Jq[0, a] * Jq[0, b] + Jq[1, a] * Jq[1, b] + Jq[2, a] * Jq[2, b])).sum(-1)
            C[:, a, b] += h
            if b != a:
                C[:, b, a] += h
    return C


class _DirectProblem:
    """Residuals evaluated anchor by anchor: any residual, any robust loss."""

    def __init__(self, anchors, d, wm, tags_b, residual, robust, robust_scale):
        self.anchors, self.d, self.wm, self.tags_b = anchors, d, wm, tags_b
        self.residual, self.robust, self.scale = residual, robust, robust_scale

    def cost(self, st) -> Tensor:
        q, _ = st.tags_soa(self.tags_b)
        r, _ = _residuals(q, self.anchors, self.d, self.residual, with_jacobian=False)
        return (_robust_weights(r, self.robust, self.scale)[1] * self.wm).flatten(1).sum(-1)

    def normal_equations(self, st) -> tuple[Tensor, Tensor, Tensor]:
        """J^T W J, J^T W r and, for the squared residual without robust loss, the Newton
        terms (`_newton_terms`; None otherwise)."""
        q, Jq = st.tags_soa(self.tags_b)
        r, dr_dq = _residuals(q, self.anchors, self.d, self.residual)
        w = _robust_weights(r, self.robust, self.scale)[0] * self.wm
        G, gq = _tag_blocks(dr_dq, r, w)
        H, g = _assemble_soa(Jq, G, gq)
        C = None
        if self.residual == "squared" and self.robust is None:
            C = _newton_terms(st, Jq, self.tags_b, (w * r).sum(-1), gq)
        return H, g, C

    def take(self, keep: Tensor) -> _DirectProblem:
        return _DirectProblem(
            self.anchors,
            self.d[keep],
            self.wm[keep],
            self.tags_b,
            self.residual,
            self.robust,
            self.scale,
        )


class _MomentProblem:
    """The squared residual without robust loss, through per-tag anchor moments.

    With q' = q - c and a' = a - c (c: the tag's initial position, to keep the numbers small),
    r_a = |q'|^2 - 2 q'.a' + k_a with k_a = |a'|^2 - d_a^2, so every sum over anchors of the
    cost, the gradient and the Gauss-Newton blocks is a polynomial in q' whose coefficients are
    weighted moments of a' and k. They are computed once; each iteration then costs O(T*M)
    instead of O(T*M*A). Tensors are stored components-first ([3, T, M], [3, 3, T, M]) because
    elementwise torch ops on trailing dimensions of size 3 are several times slower.
    """

    def __init__(self, anchors, d, wm, tags_b, center):
        self.tags_b, self.center = tags_b, center  # [3,T,M]
        a = anchors.T[:, None, None, :] - self.center[..., None]  # [3,T,M,A]
        k = (a * a).sum(0) - d * d  # [T,M,A]
        w = wm
        wk = w * k
        wa = w * a  # [3,T,M,A]
        self.S0 = w.sum(-1)  # [T,M]
        self.S1 = wa.sum(-1)  # [3,T,M]
        self.S2 = torch.stack(
            [torch.stack([(wa[i] * a[j]).sum(-1) for j in range(3)]) for i in range(3)]
        )
        self.K0 = wk.sum(-1)
        self.K1 = (wa * k).sum(-1)
        self.K2 = (wk * k).sum(-1)

    def _local(self, st):
        q, Jq = st.tags_soa(self.tags_b)
        return q - self.center, Jq  # [3,T,M], [3,P,T,M]

    def cost(self, st) -> Tensor:
        q, _ = self._local(st)
        S1, S2, K1 = self.S1, self.S2, self.K1
        s = q[0] * q[0] + q[1] * q[1] + q[2] * q[2]
        S1q = S1[0] * q[0] + S1[1] * q[1] + S1[2] * q[2]
        K1q = K1[0] * q[0] + K1[1] * q[1] + K1[2] * q[2]
        qS2q = (
            S2[0, 0] * q[0] * q[0]
            + S2[1, 1] * q[1] * q[1]
            + S2[2, 2] * q[2] * q[2]
            + 2 * (S2[0, 1] * q[0] * q[1] + S2[0, 2] * q[0] * q[2] + S2[1, 2] * q[1] * q[2])
        )
        c = self.S0 * s * s + 4 * qS2q + self.K2 - 4 * s * S1q + 2 * s * self.K0 - 4 * K1q
        return c.sum(-1)

    def normal_equations(self, st) -> tuple[Tensor, Tensor, Tensor]:
        """As `_DirectProblem.normal_equations` (always with the Newton terms)."""
        q, Jq = self._local(st)
        S0, S1, S2 = self.S0, self.S1, self.S2
        s = q[0] * q[0] + q[1] * q[1] + q[2] * q[2]  # [T,M]
        S1q = S1[0] * q[0] + S1[1] * q[1] + S1[2] * q[2]
        sum_r = S0 * s - 2 * S1q + self.K0  # sum_a w r_a
        G = q.new_empty(3, 3, *s.shape)
        gq = q.new_empty(3, *s.shape)
        for i in range(3):
            S2q_i = S2[i, 0] * q[0] + S2[i, 1] * q[1] + S2[i, 2] * q[2]
            # sum_a w r_a dr_a/dq with dr/dq = 2 (q - a)
            gq[i] = 2 * (q[i] * sum_r - (s * S1[i] - 2 * S2q_i + self.K1[i]))
            for j in range(i, 3):
                G[i, j] = 4 * (S0 * q[i] * q[j] - q[i] * S1[j] - S1[i] * q[j] + S2[i, j])
                G[j, i] = G[i, j]
        H, g = _assemble_soa(Jq, G, gq)
        return H, g, _newton_terms(st, Jq, self.tags_b, sum_r, gq)

    def take(self, keep: Tensor) -> _MomentProblem:
        new = object.__new__(_MomentProblem)
        new.tags_b = self.tags_b
        new.S0, new.K0, new.K2 = self.S0[keep], self.K0[keep], self.K2[keep]
        for name in ("center", "S1", "K1"):
            setattr(new, name, getattr(self, name)[:, keep])
        new.S2 = self.S2[:, :, keep]
        return new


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
    Returns q [T,M,3], per-tag usability [T,M] and the solved squared norm [T,M] (the last
    unknown).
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
    # (A^T W A) per tag and frame as one matmul over the anchors: [T*M, A] @ [A, n*n]
    AtA = w.reshape(-1, w.shape[-1]) @ (rows[:, :, None] * rows[:, None, :]).reshape(len(rows), -1)
    AtA = AtA.reshape(*w.shape[:2], n, n)
    Atb = (w * b) @ rows  # [T,M,n]
    # A small ridge keeps rank-deficient systems (e.g. coplanar anchors along z) solvable.
    scale = AtA.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1.0)[..., None, None]
    sol = torch.linalg.solve(AtA + 1e-9 * scale * torch.eye(n, dtype=AtA.dtype), Atb)
    usable = mask.sum(-1) >= need
    if tags_z is not None:
        q = torch.cat([sol[..., :2], tags_z[None, :, None].expand(*sol.shape[:2], 1)], dim=-1)
    else:
        q = sol[..., :3]
    return torch.where(usable[..., None], q, torch.zeros_like(q)), usable, sol[..., -1]


def resolve_mirror(
    ssr_a, ssr_b, n_free, tag_gap, h_a, h_b, side: float | None, threshold: float, tol: float
):
    """Choose between a frame's solution ``a`` and its mirror-start solution ``b`` (numpy).

    Args:
        ssr_a, ssr_b: [T] sums of squared range residuals (m^2) of the two solutions.
        n_free: [T] ranges minus unknowns (degrees of freedom of the residual).
        tag_gap: [T] largest distance between the two solutions' tag positions (m).
        h_a, h_b: [T] the bodies' heights above the anchors' plane (along its upward normal).
        side: None, or -1 / +1: the side of the plane the body is known to be on.
        threshold: the cost gap, in units of the residual variance (the best fit's, at least
            `MIRROR_SIGMA_FLOOR` squared), above which one solution is clearly better.
        tol: solutions whose tags are closer than this (m) are one solution, not two.

    Returns:
        take_b [T] (use ``b``), ambiguous [T] (two distinct solutions fit and ``side`` is None).
    """
    var = np.maximum(np.minimum(ssr_a, ssr_b) / np.maximum(n_free, 1), MIRROR_SIGMA_FLOOR**2)
    gap = (ssr_b - ssr_a) / var
    distinct = tag_gap >= tol
    tie = distinct & (np.abs(gap) <= threshold)
    take_b = distinct & (gap < -threshold)
    if side is None:
        return take_b, tie
    return take_b | (tie & (side * h_b > side * h_a)), np.zeros_like(tie)


def _linear_tag_positions_3d(ranges, mask, anchors, side):
    """Per-tag 3-D multilateration in the anchors' principal frame.

    When the anchors are coplanar (`anchor_plane`) the out-of-plane coordinate is recovered
    from |q|^2 with the sign given by ``side``.
    """
    center, R, spread, flat = anchor_plane(anchors.numpy())
    center, R = torch.from_numpy(center).to(anchors), torch.from_numpy(R).to(anchors)
    a_f = (anchors - center) @ R  # anchors in the principal frame
    if not flat:
        q_f, usable, _ = _linear_tag_positions(ranges, mask, a_f)
    else:
        zeros = torch.zeros(ranges.shape[1], dtype=ranges.dtype)
        q_f, usable, s = _linear_tag_positions(ranges, mask, a_f, tags_z=zeros)
        # The last unknown was s = |q_xy|^2 + h^2 (h: height above the anchors' plane).
        h = side * (s - (q_f[..., :2] ** 2).sum(-1)).clamp_min(0).sqrt()
        q_f = torch.cat([q_f[..., :2], h[..., None]], dim=-1)
    return q_f @ R.T + center, usable


def _initial_state(ranges, mask, anchors, tags_b, planar, height, init, side, rotation=True):
    T = ranges.shape[0]
    dtype = ranges.dtype
    centroid = anchors.mean(0)
    if planar:
        q, usable, _ = _linear_tag_positions(ranges, mask, anchors, tags_b[:, 2] + height)
        w = usable.to(dtype)  # [T,M]
        wsum = w.sum(-1, keepdim=True).clamp_min(1e-12)
        q_c = (w[..., None] * q[..., :2]).sum(1) / wsum  # [T,2]
        t_c = (w @ tags_b[:, :2]) / wsum
        qd = q[..., :2] - q_c[:, None]
        td = tags_b[None, :, :2] - t_c[:, None]
        cross = (w * (td[..., 0] * qd[..., 1] - td[..., 1] * qd[..., 0])).sum(-1)
        dot = (w * (td * qd).sum(-1)).sum(-1)
        yaw = torch.where(
            (w.sum(-1) >= 2) & rotation, torch.atan2(cross, dot), torch.zeros_like(cross)
        )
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
        return (_PosePlanar if rotation else _PositionPlanar)(x0, height)
    q, usable = _linear_tag_positions_3d(ranges, mask, anchors, side)
    w = usable.to(dtype)
    n_tags = w.sum(-1)
    R, p = roma.rigid_points_registration(
        tags_b.expand(T, -1, -1), q, weights=w + 1e-12 * (n_tags[:, None] == 0)
    )
    eye = torch.eye(3, dtype=dtype).expand(T, 3, 3)
    R = torch.where(((n_tags >= 3) & rotation)[:, None, None], R, eye)
    # With fewer than 3 tags the rotation is unknown: keep identity, put the body on the tags.
    q_mean = (w[..., None] * q).sum(1) / n_tags.clamp_min(1)[:, None]
    p_few = (
        q_mean
        - torch.einsum("tij,mj->ti", R, (w[..., None] * tags_b).sum(1))
        / n_tags.clamp_min(1)[:, None]
    )
    p = torch.where(((n_tags >= 3) & rotation)[:, None], p, p_few)
    p = torch.where((n_tags > 0)[:, None], p, centroid.expand(T, 3))
    if init is not None:
        ok = torch.isfinite(init).all(-1)
        p = torch.where(ok[:, None], init[:, :3], p)
        R = torch.where(ok[:, None, None], roma.unitquat_to_rotmat(init[:, 3:7]), R)
    return (_Pose6 if rotation else _Position)(p, R)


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
    max_residual: float = 1.0,
    min_anchors: int = 0,
    side: float | None = None,
    rotation: bool | None = None,
    mirror_threshold: float = MIRROR_THRESHOLD,
    mirror_tol: float = MIRROR_TOL,
    dtype: torch.dtype = torch.float64,
    moments: bool = True,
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
        max_residual: frames whose RMS range residual ||q - a|| - d (m) at the solution exceeds
            this are flagged inconsistent (a diverged solve or gross outliers).
        min_anchors: frames whose ranges reach fewer distinct anchors than this are flagged
            too few (0: only the count of ranges against the unknowns is checked). With one or
            two anchors left the four tags still give enough ranges, and a fit of low residual,
            for a pose that can be metres off.
        side: for coplanar anchors (6-DoF), a prior on the side of their plane the body is on:
            -1 below (the plane's normal points up in W), +1 above, None unknown. Each frame is
            solved from both sides; when the ranges fit both mirror images equally well (see
            `resolve_mirror`) ``side`` picks one, and without it the frame is flagged
            ``mirror_ambiguous``.
        rotation: solve the rotation (True) or the position alone at the initial rotation
            (False); None: wherever the tags can fix it (`rotation_observable`).
        mirror_threshold: the cost gap (in units of the residual variance) that makes one
            mirror image clearly better: 10.83 is chi-square(1) at 0.999.
        mirror_tol: mirror solutions whose tags lie closer than this (m) are one solution.
        moments: for the squared residual without robust loss, iterate on per-tag anchor
            moments (exact, several times faster); False evaluates anchor by anchor.
        dtype: compute precision; float32 is about twice as fast and still sub-millimetre
            on ranges of tens of metres.
    """
    check_options(residual, robust, planar, height)
    check_min_anchors(min_anchors)
    if side not in (None, -1, 1, -1.0, 1.0):
        raise ValueError(f"side must be null, -1 or +1, not {side!r}")
    ranges, anchors, tags_b = (x.to(dtype) for x in (ranges, anchors_w, tags_b))
    mask = mask.bool() & torch.isfinite(ranges) & (ranges > 0)
    ranges = torch.where(mask, ranges, torch.zeros_like(ranges))
    if init is not None:
        init = init.to(dtype)
    w_mask = mask.to(dtype)
    n_ranges = mask.flatten(1).sum(-1)

    def problem_at(state):
        if residual == "squared" and robust is None and moments:
            return _MomentProblem(anchors, ranges, w_mask, tags_b, state.tags_soa(tags_b)[0])
        return _DirectProblem(anchors, ranges, w_mask, tags_b, residual, robust, robust_scale)

    def solve_from(state):
        return _levenberg_marquardt(problem_at(state), state, max_iters, tol, step_tol)

    if rotation is None:
        rotation = rotation_observable(tags_b.numpy(), planar)
    first_side = -1.0 if side is None else float(side)
    state = _initial_state(
        ranges, mask, anchors, tags_b, planar, height, init, first_side, bool(rotation)
    )
    P = state.dof
    state, cost_out, it = solve_from(state)
    ssr = _range_ssr(state, tags_b, anchors, ranges, w_mask)
    ambiguous = torch.zeros(len(ssr), dtype=torch.bool)
    center, axes, _, flat = anchor_plane(anchors.numpy())
    if flat and not planar:
        normal = torch.from_numpy(axes[:, 2]).to(dtype)
        c = torch.from_numpy(center).to(dtype)
        mirror, cost_m, it_m = solve_from(_mirror_image(state, tags_b, c, normal))
        ssr_m = _range_ssr(mirror, tags_b, anchors, ranges, w_mask)
        gap = (state.tags_soa(tags_b)[0] - mirror.tags_soa(tags_b)[0]).norm(dim=0).amax(-1)
        take, amb = resolve_mirror(
            ssr.numpy(),
            ssr_m.numpy(),
            (n_ranges - P).numpy(),
            gap.numpy(),
            ((state.p - c) @ normal).numpy(),
            ((mirror.p - c) @ normal).numpy(),
            side,
            mirror_threshold,
            mirror_tol,
        )
        take, ambiguous = torch.from_numpy(take), torch.from_numpy(amb)
        idx = take.nonzero()[:, 0]
        state.put(idx, mirror.take(idx))
        cost_out[idx], ssr[idx] = cost_m[idx], ssr_m[idx]
        it = max(it, it_m)
    dop = _dop(state, tags_b, anchors, w_mask)
    status = torch.full((len(ssr),), STATUS_OK, dtype=torch.int8)
    status[ambiguous] = STATUS_AMBIGUOUS
    rms = (ssr / n_ranges.clamp_min(1)).sqrt()
    status[~(rms <= max_residual)] = STATUS_INCONSISTENT
    status[~(dop <= max_dop)] = STATUS_DEGENERATE
    status[n_ranges < P] = STATUS_TOO_FEW
    status[mask.any(1).sum(-1) < min_anchors] = STATUS_TOO_FEW
    return LSResult(state.poses(), status, n_ranges, cost_out, dop, it, bool(rotation))


def _levenberg_marquardt(problem, state, max_iters: int, tol: float, step_tol: float):
    """Batched LM from ``state``: (solved state, final cost [T], iterations run)."""
    T, P = len(state), state.dof
    dtype = state.dtype
    cost_out = torch.zeros(T, dtype=dtype)
    # The active set shrinks as frames converge, so late iterations touch only a few frames.
    idx = torch.arange(T)
    st = state.take(idx)
    cost = problem.cost(st)
    lam = torch.full((T,), LM_DAMPING0, dtype=dtype)
    nu = torch.full((T,), 2.0, dtype=dtype)
    eye = torch.eye(P, dtype=dtype)
    it = 0
    for it in range(1, max_iters + 1):
        H, g, C = problem.normal_equations(st)
        diag = H.diagonal(dim1=-2, dim2=-1).clamp_min(1e-12)
        A = H + lam[:, None, None] * torch.diag_embed(diag) + 1e-12 * eye
        if C is not None:
            # Newton where its damped Hessian is positive definite, Gauss-Newton elsewhere.
            newton = (torch.linalg.cholesky_ex(A + C)[1] == 0)[:, None, None]
            A, H = torch.where(newton, A + C, A), torch.where(newton, H + C, H)
        dx = torch.linalg.solve(A, -g)
        cand = st.step(dx, torch.ones(len(idx), dtype=torch.bool))
        cost2 = problem.cost(cand)
        better = torch.isfinite(cost2) & (cost2 < cost)
        rel = (cost - cost2) / cost.clamp_min(1e-30)
        # Nielsen's damping update from the gain ratio (actual / predicted cost decrease).
        predicted = -(2 * (g * dx).sum(-1) + (dx * (H @ dx[..., None])[..., 0]).sum(-1))
        rho = ((cost - cost2) / predicted.clamp_min(1e-300)).clamp_max(10.0)
        st = st.step(dx, better)
        cost = torch.where(better, cost2, cost)
        shrink = torch.clamp(1 - (2 * rho - 1) ** 3, min=1 / 3)
        lam = torch.where(better, lam * shrink, lam * nu).clamp(1e-12, 1e9)
        nu = torch.where(better, torch.full_like(nu, 2.0), nu * 2)
        # Converged: the proposed step is negligible, or an accepted step barely lowered the cost.
        done = (dx.abs().amax(-1) < step_tol) | (better & (rel < tol)) | (lam >= 1e9)
        if it == max_iters:
            done = torch.ones_like(done)
        if bool(done.any()):
            state.put(idx[done], st.take(done))
            cost_out[idx[done]] = cost[done]
            keep = ~done
            if not bool(keep.any()):
                break
            idx, st, problem = idx[keep], st.take(keep), problem.take(keep)
            cost, lam, nu = cost[keep], lam[keep], nu[keep]
    return state, cost_out, it


def _mirror_image(state: _Pose6, tags_b: Tensor, center: Tensor, normal: Tensor) -> _Pose6:
    """The rigid pose closest to ``state``'s tags reflected through the plane (center, normal):
    the start of the mirror solve (exact when the tags are coplanar in B)."""
    q = state.tags_soa(tags_b)[0]  # [3,T,M]
    n = normal[:, None, None]
    q_m = (q - 2 * ((q - center[:, None, None]) * n).sum(0) * n).permute(1, 2, 0)  # [T,M,3]
    p = state.p - 2 * ((state.p - center) @ normal)[:, None] * normal
    if len(tags_b) < 3 or state.dof == 3:  # no rotation to fit: reflect the position only
        return type(state)(p, state.R.clone())
    R, p = roma.rigid_points_registration(tags_b.expand(len(q_m), -1, -1), q_m)
    return _Pose6(p, R)


def _range_ssr(state, tags_b: Tensor, anchors: Tensor, ranges: Tensor, w_mask: Tensor) -> Tensor:
    """[T] sum over valid ranges of the squared range residual ||q - a|| - d (m^2)."""
    r, _ = _residuals(state.tags_soa(tags_b)[0], anchors, ranges, "range", with_jacobian=False)
    return (r * r * w_mask).flatten(1).sum(-1)


def _dop(state, tags_b: Tensor, anchors: Tensor, w_mask: Tensor) -> Tensor:
    """Position dilution of precision of the range residual at ``state`` (inf if singular)."""
    q, Jq = state.tags_soa(tags_b)
    r, dr_dq = _residuals(q, anchors, torch.zeros_like(w_mask), "range")
    H, _ = _assemble_soa(Jq, *_tag_blocks(dr_dq, r, w_mask))
    n_pos = state.pos_dof
    # Equilibrate before the Cholesky test so that the threshold is scale-free.
    s = H.diagonal(dim1=-2, dim2=-1).clamp_min(1e-30).rsqrt()
    Hs = H * s[:, :, None] * s[:, None, :]
    L, info = torch.linalg.cholesky_ex(Hs + 1e-12 * torch.eye(H.shape[-1], dtype=H.dtype))
    Hinv = torch.cholesky_inverse(L) * s[:, :, None] * s[:, None, :]
    dop = Hinv.diagonal(dim1=-2, dim2=-1)[:, :n_pos].sum(-1).clamp_min(0).sqrt()
    bad = (info != 0) | ~torch.isfinite(dop) | (L.diagonal(dim1=-2, dim2=-1).amin(-1) < 1e-5)
    return torch.where(bad, torch.full_like(dop, float("inf")), dop)


def solve_sequence(seq, ranges=None, **kw) -> LSResult:
    """`solve_poses` on every step of a `Sequence` (numpy in), with its metadata: planar and
    height, and ``body_side`` as ``side`` unless ``kw`` gives one.

    Args:
        seq: the sequence.
        ranges: optional [T, M, A] ranges to use instead of ``seq.ranges`` (e.g. bias-corrected).
        **kw: any other `solve_poses` argument.
    """
    if kw.get("side") is None:
        kw["side"] = seq.meta.side
    return solve_poses(
        torch.from_numpy(seq.ranges if ranges is None else ranges),
        torch.from_numpy(seq.mask),
        torch.from_numpy(seq.anchors_w),
        torch.from_numpy(seq.tags_b),
        planar=seq.meta.planar,
        height=seq.meta.height,
        **kw,
    )
