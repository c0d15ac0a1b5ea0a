"""The least-squares core: the body pose of one frame from its multi-tag UWB ranges.

Every range solver of the package runs these functions: the batched ULS
(`nrio.lsq.uls.solve_poses`, `solve_frames` over a sequence) and the one-frame solver
(`nrio.lsq.uls.FrameSolver`: ULS-kNN, the Localizer's ULS prior). A frame is solved by
Levenberg-Marquardt with analytic Jacobians, from a closed-form linear start or a given pose,
and then judged (``STATUS_*``).

State: x [3] and R [3,3]. 6-DoF: x is the position of B in W and R its rotation, updated on the
right by a rotation vector (unknowns dp, dtheta); planar: x = (x, y, yaw) at the known body
height (R unused). Position only (``rotation`` False: the tags cannot fix the rotation): the
position alone (3 unknowns; planar 2) at the start's rotation.

Residuals, per valid tag-anchor range d (tag position q in W, anchor a): ``squared``
||q - a||^2 - d^2 (the paper's) or ``range`` ||q - a|| - d, optionally under a robust loss
(``huber`` or ``cauchy`` with scale ``scale``, by iteratively reweighted least squares). The
normal equations are reduced per tag (J^T W J = sum_m Jq_m^T S_m Jq_m, Jq_m = dq_m/dx). For the
squared residual without robust loss the steps are Newton's (exact Hessian) wherever its damped
form is positive definite: that residual is large (m^2) wherever ranges are biased, and
Gauss-Newton then converges linearly, stopping up to 10 % above the minimum cost on the tunnel
flights within 30 iterations. Damping: Nielsen's update from the gain ratio.

Linear start: per tag, multilateration (linear in q and |q|^2; planar at the tag's known
height; with coplanar anchors, `anchor_plane`, the out-of-plane coordinate from |q|^2 on the
side ``side`` of their plane), then a weighted rigid fit of the lever arms onto those positions.

Coplanar anchors (6-DoF): the ranges cannot tell a pose from its mirror image through the
anchors' plane. Each frame is solved a second time from its first solution reflected through
that plane, and `resolve_mirror` keeps the image that explains the ranges clearly better, the
``side`` prior's on a tie, or flags the frame ``STATUS_AMBIGUOUS``.

Compiled by numba (``cache=True``: numba's cache next to this file, or per process where no
cache directory is writable; a first compilation takes about half a minute), without fastmath:
NaN and inf behave as in numpy. ``NUMBA_DISABLE_JIT=1`` (numba's own switch) runs the same
source by the interpreter, milliseconds per frame.
"""

from __future__ import annotations

import math
import warnings
from collections import namedtuple

import numba
import numpy as np

from nrio.geometry.nominal import anchor_plane

# A copy of this module executed with _INTERPRETED set runs its kernels uncompiled (the tests'
# reference for the compiled code).
_COMPILED: bool = not globals().get("_INTERPRETED", False)

STATUS_OK = 0
STATUS_TOO_FEW = 1  # fewer valid ranges than unknowns (or than ``min_anchors`` anchors)
STATUS_DEGENERATE = 2  # geometry leaves the pose unobservable (dilution of precision too high)
STATUS_INCONSISTENT = 3  # the solution does not explain its ranges (diverged or outliers)
STATUS_AMBIGUOUS = 4  # coplanar anchors: the pose and its mirror image explain the ranges equally
ROBUST_CODES = {None: 0, "huber": 1, "cauchy": 2}
LM_DAMPING0 = 1e-3  # initial Levenberg-Marquardt damping, relative to diag(J^T J)
MIRROR_SIGMA_FLOOR = 0.01  # m: the smallest range noise the mirror test assumes
MIRROR_THRESHOLD = 10.83  # cost gap (in residual variances) of a clear winner: chi2(1) at 0.999
MIRROR_TOL = 0.05  # m: mirror solutions whose tags lie closer than this are one solution
LIN_3D, LIN_HEIGHT, LIN_FLAT = 0, 1, 2  # linear start: q free; q_z known; q_z from |q|^2


def jit(fn):
    """``numba.njit(cache=True)``, or without the cache where numba finds no writable place for
    it (a read-only install without a user cache directory): numba raises then, at decoration."""
    opts = dict(nogil=True, error_model="numpy")
    try:
        return numba.njit(cache=True, **opts)(fn)
    except RuntimeError as err:  # "cannot cache function ...: no locator available"
        warnings.warn(
            f"nrio.lsq.core: {err}; compiling without a cache", RuntimeWarning, stacklevel=2
        )
        return numba.njit(**opts)(fn)


def _kernel(fn):
    """A kernel: compiled (`jit`), or left as it is in an interpreted copy of this module.

    Kernels copy and fill their small arrays element by element: numba's slice assignments
    (``R[:, :] = Rc``) of 3 x 3 arrays cost 8-12 % of `solve_frames`' throughput here."""
    return jit(fn) if _COMPILED else fn


# ------------------------------------------------------------------------------ the problem
def operand(x) -> np.ndarray:
    """``x`` as a kernel operand: a new float64, C-contiguous, writable array (the one array
    type of the compiled signatures; a read-only or strided one would compile another)."""
    return np.array(x, dtype=np.float64, order="C")


# The options of `nrio.lsq.uls.SolverOptions` the kernels read as they are.
OPTIONS = (
    "robust_scale",  # in the residual's units
    "max_iters",
    "tol",  # converged: relative cost decrease below tol ...
    "step_tol",  # ... or largest update below step_tol
    "max_dop",
    "max_residual",  # m, RMS range residual
    "min_anchors",
    "mirror_threshold",
    "mirror_tol",
)
Setup = namedtuple(
    "Setup",
    [
        "anchors",  # [A,3] in W
        "tags",  # [M,3] lever arms in B
        "planar",
        "height",  # planar: the body height
        "rotation",  # solve the rotation (else the position alone)
        "dof",  # unknowns: 6 / 3 (planar); position only 3 / 2
        "squared",  # residual: squared (else range)
        "robust",  # ROBUST_CODES
        "side",  # -1 / +1: the side of the anchors' plane the body is on; 0: unknown
        *OPTIONS,
        "lin_rows",  # [A,n] rows of the linear system per tag (n = 4: 3-D, 3: q_z known / flat)
        "lin_b0",  # [M,A] its right-hand side less d^2
        "lin_mode",  # LIN_*
        "tags_z",  # [M] planar: the tags' heights in W
        "center",  # [3] the anchors' principal frame (6-DoF; planar: 0, I) ...
        "axes",  # [3,3] ... its axes as columns, the third the plane's normal
        "centroid",  # [3] of the anchors: the start where no tag is located
        "mirrored",  # coplanar anchors, 6-DoF: solve the mirror image too
    ],
)


def make_setup(anchors_w, tags_b, planar: bool, height: float | None, rotation: bool, options):
    """The kernels' description of a problem: the anchors, the tags, the body's geometry,
    whether to solve the rotation and the checked ``options`` (`nrio.lsq.uls.SolverOptions`),
    with what the linear start needs from the anchors precomputed: every array float64 and
    contiguous, every scalar of one type, so that one compiled signature serves all problems."""
    anchors, tags = operand(anchors_w).reshape(-1, 3), operand(tags_b).reshape(-1, 3)
    A, M = len(anchors), len(tags)
    ones = np.ones((A, 1))
    tags_z = np.zeros(M)
    if planar:
        center, axes, flat = np.zeros(3), np.eye(3), False
        tags_z = tags[:, 2] + float(height)
        rows = np.concatenate([-2 * anchors[:, :2], ones], axis=1)
        b0 = -((tags_z[:, None] - anchors[None, :, 2]) ** 2) - (anchors[:, :2] ** 2).sum(-1)
        mode = LIN_HEIGHT
    else:
        center, axes, _, flat = anchor_plane(anchors)
        a_f = (anchors - center) @ axes  # the anchors in their principal frame
        rows = np.concatenate([-2 * (a_f[:, :2] if flat else a_f), ones], axis=1)
        b0 = np.broadcast_to(-(a_f**2).sum(-1), (M, A))
        mode = LIN_FLAT if flat else LIN_3D
    rotation = bool(rotation)
    return Setup(
        anchors=anchors,
        tags=tags,
        planar=bool(planar),
        height=float(height or 0.0),
        rotation=rotation,
        dof=int((3 if planar else 6) if rotation else (2 if planar else 3)),
        squared=options.residual == "squared",
        robust=int(ROBUST_CODES[options.robust]),
        side=float(options.side or 0.0),
        **{name: getattr(options, name) for name in OPTIONS},
        lin_rows=operand(rows),
        lin_b0=operand(b0),
        lin_mode=int(mode),
        tags_z=operand(tags_z),
        center=operand(center),
        axes=operand(axes),
        centroid=operand(anchors.mean(0) if A else np.zeros(3)),
        mirrored=bool(flat and not planar),
    )


# ------------------------------------------------------------------------ small helpers
@_kernel
def _max(a, b):
    """max(a, b) keeping a NaN ``a`` (a clamp: ``_max(x, floor)``)."""
    return b if b > a else a


@_kernel
def _min(a, b):
    return b if b < a else a


@_kernel
def _rotvec_into(x, y, z, out):
    """Rodrigues' formula, R = I + a [w]x + b [w]x^2, for w = (x, y, z) into ``out`` [3,3]."""
    th2 = x * x + y * y + z * z
    if th2 < 1e-8:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    out[0, 0] = 1.0 - b * (y * y + z * z)
    out[0, 1] = b * x * y - a * z
    out[0, 2] = b * x * z + a * y
    out[1, 0] = b * x * y + a * z
    out[1, 1] = 1.0 - b * (x * x + z * z)
    out[1, 2] = b * y * z - a * x
    out[2, 0] = b * x * z - a * y
    out[2, 1] = b * y * z + a * x
    out[2, 2] = 1.0 - b * (x * x + y * y)


@_kernel
def rotvec_to_matrix(w):
    """The rotation matrix [3,3] of the rotation vector ``w`` [3]."""
    out = np.empty((3, 3))
    _rotvec_into(w[0], w[1], w[2], out)
    return out


@_kernel
def quat_to_matrix(q):
    """The rotation matrix [3,3] of the quaternion ``q`` [4] (x y z w, normalised here)."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    x, y, z, w = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    R = np.empty((3, 3))
    R[0, 0], R[0, 1], R[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
    R[1, 0], R[1, 1], R[1, 2] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
    R[2, 0], R[2, 1], R[2, 2] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
    return R


@_kernel
def matrix_to_quat(R):
    """The unit quaternion [4] (x y z w, w >= 0 as `nrio.geometry.rotations.pr_to_poses`) of
    the rotation matrix ``R`` [3,3] (Shepperd's method, up to the scale the norm removes)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        x, y, z, w = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], 1 + tr
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        x, y, z, w = 1 + 2 * R[0, 0] - tr, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[2, 1] - R[1, 2]
    elif R[1, 1] > R[2, 2]:
        x, y, z, w = R[0, 1] + R[1, 0], 1 + 2 * R[1, 1] - tr, R[1, 2] + R[2, 1], R[0, 2] - R[2, 0]
    else:
        x, y, z, w = R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1 + 2 * R[2, 2] - tr, R[1, 0] - R[0, 1]
    n = math.sqrt(x * x + y * y + z * z + w * w) * (-1.0 if w < 0 else 1.0)
    q = np.empty(4)
    q[0], q[1], q[2], q[3] = x / n, y / n, z / n, w / n
    return q


@_kernel
def _cholesky(Mat, L):
    """Lower Cholesky factor of the symmetric Mat [P,P] (its lower triangle) into L; False
    where a pivot is not positive (LAPACK potrf's test: NaN passes)."""
    P = Mat.shape[0]
    for j in range(P):
        s = Mat[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if s <= 0.0:
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, P):
            v = Mat[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / L[j, j]
        for i in range(j):
            L[i, j] = 0.0
    return True


@_kernel
def _cho_solve(L, rhs, out):
    """out = (L L^T)^-1 rhs for the lower Cholesky factor L [P,P] (`_cholesky`)."""
    P = L.shape[0]
    for i in range(P):  # L y = rhs
        v = rhs[i]
        for k in range(i):
            v -= L[i, k] * out[k]
        out[i] = v / L[i, i]
    for i in range(P - 1, -1, -1):  # L^T out = y
        v = out[i]
        for k in range(i + 1, P):
            v -= L[k, i] * out[k]
        out[i] = v / L[i, i]


@_kernel
def _det3(Mat):
    return (
        Mat[0, 0] * (Mat[1, 1] * Mat[2, 2] - Mat[1, 2] * Mat[2, 1])
        - Mat[0, 1] * (Mat[1, 0] * Mat[2, 2] - Mat[1, 2] * Mat[2, 0])
        + Mat[0, 2] * (Mat[1, 0] * Mat[2, 1] - Mat[1, 1] * Mat[2, 0])
    )


@_kernel
def _add_jt_s_j(Jq, Sm, P, out):
    """out [P,P] += Jq^T Sm Jq for Jq [3,P], Sm [3,3]."""
    for k in range(3):
        for j in range(P):
            sj = Sm[k, 0] * Jq[0, j] + Sm[k, 1] * Jq[1, j] + Sm[k, 2] * Jq[2, j]
            for i in range(P):
                out[i, j] += Jq[k, i] * sj


# ------------------------------------------------------------------ state, tags, residuals
@_kernel
def _tag(S, x, R, m, q, Jq):
    """Tag m's position q [3] in W at the state (x, R) and dq/dx [3,P]."""
    t = S.tags[m]
    P = S.dof
    for i in range(3):
        for j in range(P):
            Jq[i, j] = 0.0
    Jq[0, 0] = 1.0
    Jq[1, 1] = 1.0
    if S.planar:
        c, s = math.cos(x[2]), math.sin(x[2])
        q[0] = c * t[0] - s * t[1] + x[0]
        q[1] = s * t[0] + c * t[1] + x[1]
        q[2] = t[2] + S.height
        if S.rotation:
            Jq[0, 2] = -s * t[0] - c * t[1]
            Jq[1, 2] = c * t[0] - s * t[1]
        return
    Jq[2, 2] = 1.0
    for i in range(3):
        q[i] = R[i, 0] * t[0] + R[i, 1] * t[1] + R[i, 2] * t[2] + x[i]
        if S.rotation:  # -R [t]x, the derivative of R exp(w) t in w at w = 0
            Jq[i, 3] = -(R[i, 1] * t[2] - R[i, 2] * t[1])
            Jq[i, 4] = -(R[i, 2] * t[0] - R[i, 0] * t[2])
            Jq[i, 5] = -(R[i, 0] * t[1] - R[i, 1] * t[0])


@_kernel
def _tags_w(S, x, R, out):
    """All tag positions [M,3] in W at (x, R) into ``out``."""
    Jq = np.empty((3, S.dof))
    for m in range(len(S.tags)):
        _tag(S, x, R, m, out[m], Jq)


@_kernel
def step(S, x, R, dx, xc, Rc):
    """The state (x, R) moved by the update dx [P] into (xc, Rc)."""
    for i in range(3):
        xc[i] = x[i]
    for i in range(3):
        for j in range(3):
            Rc[i, j] = R[i, j]
    n_pos = 2 if S.planar else 3
    for i in range(n_pos):
        xc[i] += dx[i]
    if not S.rotation:
        return
    if S.planar:
        xc[2] += dx[2]
        return
    dR = np.empty((3, 3))
    _rotvec_into(dx[3], dx[4], dx[5], dR)
    for i in range(3):
        for j in range(3):
            Rc[i, j] = R[i, 0] * dR[0, j] + R[i, 1] * dR[1, j] + R[i, 2] * dR[2, j]


@_kernel
def pose_to_state(S, pose, x, R):
    """A pose [7] (x y z qx qy qz qw) as the state (x, R), in place; False unless the parts
    of the pose that the state reads are finite."""
    for i in range(3):
        for j in range(3):
            R[i, j] = 1.0 if i == j else 0.0
    if S.planar:
        qx, qy, qz, qw = pose[3], pose[4], pose[5], pose[6]
        x[0], x[1] = pose[0], pose[1]
        x[2] = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
        return math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2])
    finite = True
    for i in range(7):
        finite = finite and math.isfinite(pose[i])
    for i in range(3):
        x[i] = pose[i]
    Rq = quat_to_matrix(pose[3:7])
    for i in range(3):
        for j in range(3):
            R[i, j] = Rq[i, j]
    return finite


@_kernel
def _state_to_pose(S, x, R, out):
    """The state (x, R) as a pose [7] into ``out``."""
    if S.planar:
        h = 0.5 * x[2]
        out[0], out[1], out[2] = x[0], x[1], S.height
        out[3], out[4], out[5], out[6] = 0.0, 0.0, math.sin(h), math.cos(h)
        return
    q = matrix_to_quat(R)
    for i in range(3):
        out[i] = x[i]
    for i in range(4):
        out[3 + i] = q[i]


@_kernel
def evaluate(S, d, wm, squared, robust, newton, x, R, H, g, C):
    """The cost sum_k wm_k rho(r_k) at (x, R) of the residual ``squared`` (else range) under
    the loss ``robust`` (`ROBUST_CODES`), with the normal equations H = J^T W J and
    g = J^T W r (W: the mask times the robust weights) and, with ``newton`` (squared residual,
    no robust loss), the Newton terms C = sum_k wm_k r_k d2r_k/dx2: what the exact Hessian of
    half the cost adds to H. d [M,A] ranges (0 where unmeasured), wm [M*A] the mask (0 / 1)."""
    M, A = d.shape
    P = S.dof
    for i in range(P):
        g[i] = 0.0
        for j in range(P):
            H[i, j] = 0.0
            C[i, j] = 0.0
    q = np.empty(3)
    Jq = np.empty((3, P))
    Sm = np.empty((3, 3))
    b = np.empty(3)
    diff = np.empty(3)
    drdq = np.empty(3)
    gq = np.empty(3)
    tu = np.zeros((3, 3))  # 6-DoF: sum_m t_m (R^T gq_m)^T
    cost = 0.0
    c22 = 0.0  # planar: the yaw-yaw term of the tags' curvature
    tr = 0.0
    for m in range(M):
        t = S.tags[m]
        _tag(S, x, R, m, q, Jq)
        for i in range(3):
            b[i] = 0.0
            gq[i] = 0.0
            for j in range(3):
                Sm[i, j] = 0.0
        s2 = 0.0
        for a in range(A):
            wk = wm[m * A + a]
            if wk == 0.0:
                continue
            for i in range(3):
                diff[i] = q[i] - S.anchors[a, i]
            dist2 = diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]
            if squared:
                r = dist2 - d[m, a] * d[m, a]
                for i in range(3):
                    drdq[i] = 2.0 * diff[i]
            else:
                dist = math.sqrt(_max(dist2, 1e-18))
                r = dist - d[m, a]
                for i in range(3):
                    drdq[i] = diff[i] / dist
            w, rho = wk, r * r
            if robust != 0:  # IRLS weight and robust cost rho(r)
                ar = abs(r) / S.robust_scale
                if robust == 1:
                    if ar > 1.0:
                        w, rho = wk / _max(ar, 1e-12), S.robust_scale**2 * (2.0 * ar - 1.0)
                else:
                    w, rho = wk / (1.0 + ar * ar), S.robust_scale**2 * math.log1p(ar * ar)
            cost += rho * wk
            for i in range(3):
                wd = w * drdq[i]
                b[i] += wd * r
                for j in range(3):
                    Sm[i, j] += wd * drdq[j]
            if newton:
                rw = wk * r
                s2 += rw
                for i in range(3):
                    gq[i] += rw * diff[i]
        _add_jt_s_j(Jq, Sm, P, H)
        for i in range(P):
            g[i] += Jq[0, i] * b[0] + Jq[1, i] * b[1] + Jq[2, i] * b[2]
        if not newton:
            continue
        # d2r/dq2 = 2 I: C += Jq^T (2 sum_a w r) Jq, plus gq . d2q/dx2 (gq = sum_a w r dr/dq)
        s2 *= 2.0
        for i in range(3):
            gq[i] *= 2.0
        for i in range(P):
            for j in range(P):
                C[i, j] += s2 * (Jq[0, i] * Jq[0, j] + Jq[1, i] * Jq[1, j] + Jq[2, i] * Jq[2, j])
        if not S.rotation:  # q is linear in the position
            continue
        if S.planar:  # d2q_xy/dyaw2 = -R(yaw) t_xy
            cy, sy = math.cos(x[2]), math.sin(x[2])
            c22 += gq[0] * (cy * t[0] - sy * t[1]) + gq[1] * (sy * t[0] + cy * t[1])
        else:  # d2(R exp(w) t)/dw_i dw_j = R (e_j t_i + e_i t_j) / 2 - R t delta_ij at w = 0
            for j in range(3):
                u = R[0, j] * gq[0] + R[1, j] * gq[1] + R[2, j] * gq[2]  # (R^T gq)_j
                tr += u * t[j]
                for i in range(3):
                    tu[i, j] += t[i] * u
    if newton and S.rotation:
        if S.planar:
            C[2, 2] -= c22
        else:
            for i in range(3):
                for j in range(3):
                    C[3 + i, 3 + j] += 0.5 * (tu[i, j] + tu[j, i])
                C[3 + i, 3 + i] -= tr
    return cost


@_kernel
def frame_cost(S, d, wm, x, R):
    """The cost sum_k wm_k rho(r_k) at (x, R)."""
    P = S.dof
    H, g, C = np.empty((P, P)), np.empty(P), np.empty((P, P))
    return evaluate(S, d, wm, S.squared, S.robust, False, x, R, H, g, C)


@_kernel
def _dop(S, H):
    """sqrt(tr(H^-1)) over the position; inf where the equilibrated H fails its Cholesky
    factorisation or has a pivot below 1e-5 (or the result is not finite)."""
    P = S.dof
    s = np.empty(P)
    for i in range(P):
        s[i] = 1.0 / math.sqrt(_max(H[i, i], 1e-30))
    Hs = np.empty((P, P))
    for i in range(P):
        for j in range(P):
            Hs[i, j] = H[i, j] * s[i] * s[j]
        Hs[i, i] += 1e-12
    L = np.zeros((P, P))
    if not _cholesky(Hs, L):
        return math.inf
    for i in range(P):
        if L[i, i] < 1e-5:
            return math.inf
    e, col = np.zeros(P), np.empty(P)
    trace = 0.0
    for i in range(2 if S.planar else 3):  # (H^-1)_ii = s_i^2 (Hs^-1)_ii
        e[i] = 1.0
        _cho_solve(L, e, col)
        e[i] = 0.0
        trace += col[i] * s[i] * s[i]
    value = math.sqrt(_max(trace, 0.0))
    return value if math.isfinite(value) else math.inf


# ---------------------------------------------------------------------------- the solver
@_kernel
def _levenberg_marquardt(S, d, wm, x, R):
    """LM from the state (x, R), updated in place -> (final cost, iterations run)."""
    P = S.dof
    newton = S.squared and S.robust == 0
    H, g, C = np.empty((P, P)), np.empty(P), np.empty((P, P))
    H2, g2, C2 = np.empty((P, P)), np.empty(P), np.empty((P, P))
    Am, Hl, ApC, L = np.empty((P, P)), np.empty((P, P)), np.empty((P, P)), np.empty((P, P))
    dx, rhs = np.empty(P), np.empty(P)
    xc, Rc = np.empty(3), np.empty((3, 3))
    cost = evaluate(S, d, wm, S.squared, S.robust, newton, x, R, H, g, C)
    lam, nu = LM_DAMPING0, 2.0
    it = 0
    while it < S.max_iters:
        it += 1
        for i in range(P):
            for j in range(P):
                Am[i, j] = H[i, j]
                Hl[i, j] = H[i, j]
            Am[i, i] += lam * _max(H[i, i], 1e-12) + 1e-12
        factored = False
        if newton:  # Newton where its damped Hessian is positive definite
            for i in range(P):
                for j in range(P):
                    ApC[i, j] = Am[i, j] + C[i, j]
            factored = _cholesky(ApC, L)
            if factored:
                for i in range(P):
                    for j in range(P):
                        Hl[i, j] += C[i, j]
        if not (factored or _cholesky(Am, L)):
            break
        for i in range(P):
            rhs[i] = -g[i]
        _cho_solve(L, rhs, dx)
        step(S, x, R, dx, xc, Rc)
        cost2 = evaluate(S, d, wm, S.squared, S.robust, newton, xc, Rc, H2, g2, C2)
        better = math.isfinite(cost2) and cost2 < cost
        # Nielsen's damping update from the gain ratio (actual / predicted cost decrease)
        gdx, dhd = 0.0, 0.0
        for i in range(P):
            gdx += g[i] * dx[i]
            hi = 0.0
            for j in range(P):
                hi += Hl[i, j] * dx[j]
            dhd += dx[i] * hi
        predicted = -(2.0 * gdx + dhd)
        rel = 0.0
        if better:
            rel = (cost - cost2) / _max(cost, 1e-30)
            gain = _min((cost - cost2) / _max(predicted, 1e-300), 10.0)
            for i in range(3):
                x[i] = xc[i]
                for j in range(3):
                    R[i, j] = Rc[i, j]
            cost = cost2
            H, H2 = H2, H
            g, g2 = g2, g
            C, C2 = C2, C
            lam = lam * _max(1.0 - (2.0 * gain - 1.0) ** 3, 1.0 / 3.0)
            nu = 2.0
        else:
            lam, nu = lam * nu, nu * 2.0
        lam = _min(_max(lam, 1e-12), 1e9)
        # converged: the step is negligible, or an accepted step barely lowered the cost
        small = True
        for i in range(P):
            if not abs(dx[i]) < S.step_tol:
                small = False
        if small or (better and rel < S.tol) or lam >= 1e9:
            break
    return cost, it


@_kernel
def _solve(S, d, wm, x, R):
    """Solve from (x, R), in place -> (status, cost, dop, range residual sum of squares,
    iterations). Too few ranges (or anchors): nothing solved, status TOO_FEW."""
    M, A = d.shape
    n, reached = 0, 0
    for a in range(A):
        seen = False
        for m in range(M):
            if wm[m * A + a] != 0.0:
                n += 1
                seen = True
        if seen:
            reached += 1
    if n < S.dof or reached < S.min_anchors:
        return STATUS_TOO_FEW, frame_cost(S, d, wm, x, R), math.inf, math.nan, 0
    cost, it = _levenberg_marquardt(S, d, wm, x, R)
    P = S.dof  # the range residual at the solution: its sum of squares and dop
    H, g, C = np.empty((P, P)), np.empty(P), np.empty((P, P))
    ssr = evaluate(S, d, wm, False, 0, False, x, R, H, g, C)
    dilution = _dop(S, H)
    status = STATUS_OK
    if not math.sqrt(ssr / n) <= S.max_residual:
        status = STATUS_INCONSISTENT
    if not dilution <= S.max_dop:
        status = STATUS_DEGENERATE
    return status, cost, dilution, ssr, it


@_kernel
def refine(S, d, wm, init, out):
    """One frame solved from the pose ``init`` [7] -> (status, cost, dop, iterations); the
    solution (for TOO_FEW: ``init``) into ``out`` [7]. No linear start, no mirror test."""
    x, R = np.empty(3), np.empty((3, 3))
    pose_to_state(S, init, x, R)
    status, cost, dilution, _, it = _solve(S, d, wm, x, R)
    _state_to_pose(S, x, R, out)
    return status, cost, dilution, it


# ----------------------------------------------------------------------- the linear start
@_kernel
def _rigid_fit(tags, q, w, R, p):
    """Weighted Kabsch: the rotation R [3,3] and position p [3] with q ~ R tags + p."""
    M = len(tags)
    wsum = 0.0
    mt, mq = np.zeros(3), np.zeros(3)
    for m in range(M):
        wsum += w[m]
        for i in range(3):
            mt[i] += w[m] * tags[m, i]
            mq[i] += w[m] * q[m, i]
    for i in range(3):
        mt[i] /= wsum
        mq[i] /= wsum
    cov = np.zeros((3, 3))
    for m in range(M):
        for i in range(3):
            for j in range(3):
                cov[i, j] += w[m] * (q[m, i] - mq[i]) * (tags[m, j] - mt[j])
    U, _, Vt = np.linalg.svd(cov)
    D = -1.0 if _det3(U) * _det3(Vt) < 0 else 1.0  # a rotation, not a reflection
    for i in range(3):
        for j in range(3):
            R[i, j] = U[i, 0] * Vt[0, j] + U[i, 1] * Vt[1, j] + D * U[i, 2] * Vt[2, j]
    for i in range(3):
        p[i] = mq[i] - (R[i, 0] * mt[0] + R[i, 1] * mt[1] + R[i, 2] * mt[2])


@_kernel
def _linear_start(S, d, wm, side, x, R):
    """The closed-form start (x, R), in place: each tag located by linear multilateration
    (``side``: -1 / +1, the side of coplanar anchors' plane of the 6-DoF tags), then the lever
    arms fitted onto the located tags (planar: x, y, yaw with two tags or more; 6-DoF: the
    rotation with three or more, else identity and the body on the tags' mean; no tag located:
    the anchors' centroid)."""
    M, A = d.shape
    n = S.lin_rows.shape[1]
    need = 4 if S.lin_mode == LIN_3D else 3
    q = np.zeros((M, 3))
    w = np.zeros(M)
    AtA, L = np.empty((n, n)), np.empty((n, n))
    Atb, sol = np.empty(n), np.empty(n)
    qf = np.empty(3)
    for m in range(M):
        AtA[:, :] = 0.0
        Atb[:] = 0.0
        count = 0
        for a in range(A):
            wk = wm[m * A + a]
            if wk == 0.0:
                continue
            count += 1
            bk = wk * (d[m, a] * d[m, a] + S.lin_b0[m, a])
            for i in range(n):
                Atb[i] += bk * S.lin_rows[a, i]
                for j in range(n):
                    AtA[i, j] += wk * S.lin_rows[a, i] * S.lin_rows[a, j]
        if count < need:
            continue
        # a small ridge keeps rank-deficient systems (e.g. coplanar anchors along z) solvable
        trace = 0.0
        for i in range(n):
            trace += AtA[i, i]
        ridge = 1e-9 * _max(trace / n, 1.0)
        for i in range(n):
            AtA[i, i] += ridge
        if not _cholesky(AtA, L):
            continue
        _cho_solve(L, Atb, sol)
        w[m] = 1.0
        qf[0], qf[1] = sol[0], sol[1]
        if S.lin_mode == LIN_3D:
            qf[2] = sol[2]
        elif S.lin_mode == LIN_HEIGHT:
            qf[2] = S.tags_z[m]
        else:  # the last unknown is |q_xy|^2 + h^2, h the height above the anchors' plane
            qf[2] = side * math.sqrt(_max(sol[2] - sol[0] * sol[0] - sol[1] * sol[1], 0.0))
        for i in range(3):
            q[m, i] = (
                S.axes[i, 0] * qf[0] + S.axes[i, 1] * qf[1] + S.axes[i, 2] * qf[2] + S.center[i]
            )
    located = 0.0
    for m in range(M):
        located += w[m]
    for i in range(3):
        for j in range(3):
            R[i, j] = 1.0 if i == j else 0.0
    if located == 0:
        for i in range(3):
            x[i] = S.centroid[i]
        if S.planar:
            x[2] = 0.0
        return
    if not S.planar and located >= 3 and S.rotation:
        _rigid_fit(S.tags, q, w, R, x)
        return
    qc, tc = np.zeros(3), np.zeros(3)
    for m in range(M):
        for i in range(3):
            qc[i] += w[m] * q[m, i] / located
            tc[i] += w[m] * S.tags[m, i] / located
    if not S.planar:  # rotation unknown: identity, the body on the tags
        for i in range(3):
            x[i] = qc[i] - tc[i]
        return
    yaw = 0.0
    if located >= 2 and S.rotation:  # 2-D weighted Kabsch
        cross, dot = 0.0, 0.0
        for m in range(M):
            tx, ty = S.tags[m, 0] - tc[0], S.tags[m, 1] - tc[1]
            qx, qy = q[m, 0] - qc[0], q[m, 1] - qc[1]
            cross += w[m] * (tx * qy - ty * qx)
            dot += w[m] * (tx * qx + ty * qy)
        yaw = math.atan2(cross, dot)
    c, s = math.cos(yaw), math.sin(yaw)
    x[0] = qc[0] - (c * tc[0] - s * tc[1])
    x[1] = qc[1] - (s * tc[0] + c * tc[1])
    x[2] = yaw


# ------------------------------------------------------------------------- mirror images
@_kernel
def resolve_mirror(ssr_a, ssr_b, n_free, tag_gap, h_a, h_b, side, threshold, tol):
    """Choose between a frame's solution ``a`` and its mirror-start solution ``b``.

    Args:
        ssr_a, ssr_b: their sums of squared range residuals (m^2).
        n_free: ranges minus unknowns (degrees of freedom of the residual).
        tag_gap: the largest distance between the two solutions' tag positions (m).
        h_a, h_b: the bodies' heights above the anchors' plane (along its upward normal).
        side: -1 / +1, the side of the plane the body is known to be on; 0: unknown.
        threshold: the cost gap, in units of the residual variance (the best fit's, at least
            `MIRROR_SIGMA_FLOOR` squared), above which one solution is clearly better.
        tol: solutions whose tags are closer than this (m) are one solution, not two.

    Returns:
        (take b, ambiguous: two distinct solutions fit equally and ``side`` is 0).
    """
    var = _max(_min(ssr_a, ssr_b) / _max(n_free, 1), MIRROR_SIGMA_FLOOR**2)
    gap = (ssr_b - ssr_a) / var
    distinct = tag_gap >= tol
    tie = distinct and abs(gap) <= threshold
    take_b = distinct and gap < -threshold
    if side == 0:
        return take_b, tie
    return take_b or (tie and side * h_b > side * h_a), False


@_kernel
def _mirror_start(S, x, R, xm, Rm):
    """The rigid pose (xm, Rm) closest to the tags of (x, R) reflected through the anchors'
    plane (exact when the tags are coplanar in B); without a rotation to fit, the position
    reflected."""
    M = len(S.tags)
    n, c = S.axes[:, 2], S.center
    q = np.empty((M, 3))
    _tags_w(S, x, R, q)
    for m in range(M):
        h = (q[m, 0] - c[0]) * n[0] + (q[m, 1] - c[1]) * n[1] + (q[m, 2] - c[2]) * n[2]
        for i in range(3):
            q[m, i] -= 2 * h * n[i]
    h = (x[0] - c[0]) * n[0] + (x[1] - c[1]) * n[1] + (x[2] - c[2]) * n[2]
    for i in range(3):
        xm[i] = x[i] - 2 * h * n[i]
        for j in range(3):
            Rm[i, j] = R[i, j]
    if M >= 3 and S.rotation:
        _rigid_fit(S.tags, q, np.ones(M), Rm, xm)


@_kernel
def _height(S, x):
    """The body's height above the anchors' plane."""
    n, c = S.axes[:, 2], S.center
    return (x[0] - c[0]) * n[0] + (x[1] - c[1]) * n[1] + (x[2] - c[2]) * n[2]


@_kernel
def solve_frame(S, d, wm, init, out):
    """One frame as `nrio.lsq.uls.solve_poses` solves it -> (status, cost, dop, iterations),
    the pose into ``out`` [7]: from ``init`` [7] where it is finite, else from the linear
    start; with coplanar anchors (6-DoF) also from the mirror image of that solution."""
    x, R = np.empty(3), np.empty((3, 3))
    if not pose_to_state(S, init, x, R):
        _linear_start(S, d, wm, -1.0 if S.side == 0 else S.side, x, R)
    status, cost, dilution, ssr, it = _solve(S, d, wm, x, R)
    if S.mirrored and status != STATUS_TOO_FEW:
        xm, Rm = np.empty(3), np.empty((3, 3))
        _mirror_start(S, x, R, xm, Rm)
        status_m, cost_m, dop_m, ssr_m, it_m = _solve(S, d, wm, xm, Rm)
        M = len(S.tags)
        q, q_m = np.empty((M, 3)), np.empty((M, 3))
        _tags_w(S, x, R, q)
        _tags_w(S, xm, Rm, q_m)
        gap = 0.0
        for m in range(M):
            dq = 0.0
            for i in range(3):
                dq += (q[m, i] - q_m[m, i]) ** 2
            gap = _max(gap, math.sqrt(dq))
        n_free = -S.dof
        for k in range(len(wm)):
            if wm[k] != 0.0:
                n_free += 1
        take, ambiguous = resolve_mirror(
            ssr,
            ssr_m,
            n_free,
            gap,
            _height(S, x),
            _height(S, xm),
            S.side,
            S.mirror_threshold,
            S.mirror_tol,
        )
        if take:
            x, R, status, cost, dilution = xm, Rm, status_m, cost_m, dop_m
        it = max(it, it_m)
        if ambiguous and status == STATUS_OK:
            status = STATUS_AMBIGUOUS
    _state_to_pose(S, x, R, out)
    return status, cost, dilution, it


@_kernel
def solve_frames(S, D, WM, init, poses, status, cost, dilution, iters):
    """`solve_frame` on every frame: D [T,M,A], WM [T,M*A], init [T,7] (NaN rows: the linear
    start) -> poses [T,7], status, cost, dop (``dilution``) and iterations [T], in place."""
    for k in range(D.shape[0]):
        status[k], cost[k], dilution[k], iters[k] = solve_frame(S, D[k], WM[k], init[k], poses[k])
