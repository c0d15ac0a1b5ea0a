"""The iteration loop of `nrio.lsq.frame.FrameSolver.solve`, compiled with numba.

`FrameSolver.solve` spends about 0.1 ms per Levenberg-Marquardt iteration in numpy call
overhead on a frame of a few dozen ranges. `solve_frame` runs the whole loop, from the initial
state to the final one, in one compiled call over plain float64 arrays, and adds the two
post-loop quantities of `solve` (the position dilution of precision and the range residual's
sum of squares). It takes the same iterates as the numpy code: the same parameterisation,
residuals, robust losses, Newton terms (squared residual, no robust loss) with their Cholesky
test, Nielsen damping and stopping rules. Sums are accumulated per tag (J^T W J as
sum_m Jq_m^T S_m Jq_m), so the results agree with numpy's to rounding, not bit for bit:
typically 1e-12 m; where the optimum is flat to float64 (squared residuals of long ranges) the
last Newton step changes the cost by about an ulp and one path may take it and the other not,
~1e-8 m apart (as the numpy path does with its anchors reordered). `FrameSolver` (its numpy
code) stays the reference and the fallback.

numba is optional (``pip install numba`` or the ``fast`` extra): without it ``AVAILABLE`` is
False and nothing here is compiled. Compiled code is cached next to this file (numba's
``cache=True``); where no cache directory is writable the functions compile per process.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

try:
    import numba
except ImportError:  # optional dependency: `FrameSolver` falls back to numpy
    numba = None

AVAILABLE: bool = numba is not None

ROBUST_CODES = {None: 0, "huber": 1, "cauchy": 2}


def _jit(fn):
    """``numba.njit(cache=True)``, or without the cache where numba finds no writable place for
    it (a read-only install without a user cache directory): numba raises then, at decoration.
    No fastmath: NaN and inf must behave as they do in numpy."""
    if numba is None:
        return fn
    opts = dict(nogil=True, error_model="numpy")
    try:
        return numba.njit(cache=True, **opts)(fn)
    except RuntimeError as err:  # "cannot cache function ...: no locator available"
        warnings.warn(
            f"nrio.lsq._frame_jit: {err}; compiling without a cache", RuntimeWarning, stacklevel=2
        )
        return numba.njit(**opts)(fn)


# Python's max / min on floats (the first argument unless the second compares greater / smaller,
# so NaN in the first position survives) and np.maximum with a constant (NaN propagates).
@_jit
def _pymax(a, b):
    return b if b > a else a


@_jit
def _pymin(a, b):
    return b if b < a else a


@_jit
def _npmaximum(a, b):
    return a if (a >= b or a != a) else b


@_jit
def _rotvec_to_matrix(x, y, z, out):
    """`nrio.lsq.frame.rotvec_to_matrix` into ``out`` [3,3]."""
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


@_jit
def _tag(planar, height, x, R, t, q, Jq):
    """Tag position q [3] in W of the lever arm t [3] at state (x, R), and dq/dx [3,P]
    (`FrameSolver._tags` for one tag). Planar: x = (x, y, yaw), R unused; 6-DoF: x = p."""
    if planar:
        c, s = math.cos(x[2]), math.sin(x[2])
        q[0] = c * t[0] - s * t[1] + x[0]
        q[1] = s * t[0] + c * t[1] + x[1]
        q[2] = t[2] + height
        for i in range(3):
            for j in range(3):
                Jq[i, j] = 0.0
        Jq[0, 0] = 1.0
        Jq[1, 1] = 1.0
        Jq[0, 2] = -s * t[0] - c * t[1]
        Jq[1, 2] = c * t[0] - s * t[1]
        return
    for i in range(3):
        q[i] = R[i, 0] * t[0] + R[i, 1] * t[1] + R[i, 2] * t[2] + x[i]
        for j in range(3):
            Jq[i, j] = 1.0 if i == j else 0.0
        # -R [t]x, the derivative of R exp(w) t in w at w = 0
        Jq[i, 3] = -(R[i, 1] * t[2] - R[i, 2] * t[1])
        Jq[i, 4] = -(R[i, 2] * t[0] - R[i, 0] * t[2])
        Jq[i, 5] = -(R[i, 0] * t[1] - R[i, 1] * t[0])


@_jit
def _add_jt_s_j(Jq, S, P, out):
    """out [P,P] += Jq^T S Jq for Jq [3,P], S [3,3]."""
    for k in range(3):
        for j in range(P):
            sj = S[k, 0] * Jq[0, j] + S[k, 1] * Jq[1, j] + S[k, 2] * Jq[2, j]
            for i in range(P):
                out[i, j] += Jq[k, i] * sj


@_jit
def _evaluate(anchors, tags, d, wm, planar, height, squared, robust, scale, newton, x, R, H, g, C):
    """Cost sum_k wm_k rho(r_k) at state (x, R), with the normal equations H = J^T W J,
    g = J^T W r (W: the mask times the robust weights) and, with ``newton``, the Newton terms C
    of `FrameSolver._residuals`; pairs with weight 0 add nothing but their (0-weighted) cost."""
    M, A = d.shape
    P = H.shape[0]
    H[:, :] = 0.0
    g[:] = 0.0
    if newton:
        C[:, :] = 0.0
    q = np.empty(3)
    Jq = np.empty((3, P))
    S = np.empty((3, 3))
    b = np.empty(3)
    diff = np.empty(3)
    drdq = np.empty(3)
    gq = np.empty(3)
    cost = 0.0
    c22 = 0.0  # planar: the yaw-yaw Newton term of the tags' curvature
    tu = np.zeros((3, 3))  # 6-DoF: sum_m t_m (R^T gq_m)^T
    tr = 0.0
    for m in range(M):
        t = tags[m]
        _tag(planar, height, x, R, t, q, Jq)
        S[:, :] = 0.0
        b[:] = 0.0
        s2 = 0.0
        gq[:] = 0.0
        for a in range(A):
            k = m * A + a
            for i in range(3):
                diff[i] = q[i] - anchors[a, i]
            dist2 = diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]
            if squared:
                r = dist2 - d[m, a] * d[m, a]
                for i in range(3):
                    drdq[i] = 2.0 * diff[i]
            else:
                dist = math.sqrt(_npmaximum(dist2, 1e-18))
                r = dist - d[m, a]
                for i in range(3):
                    drdq[i] = diff[i] / dist
            if robust == 0:
                w = wm[k]
                rho = r * r
            else:
                ar = abs(r) / scale
                if robust == 1:
                    if ar <= 1.0:
                        wr, rho = 1.0, r * r
                    else:
                        wr, rho = 1.0 / _npmaximum(ar, 1e-12), scale**2 * (2.0 * ar - 1.0)
                else:
                    wr, rho = 1.0 / (1.0 + ar * ar), scale**2 * math.log1p(ar * ar)
                w = wr * wm[k]
            cost += rho * wm[k]
            if w != 0.0:
                for i in range(3):
                    wd = w * drdq[i]
                    b[i] += wd * r
                    for j in range(3):
                        S[i, j] += wd * drdq[j]
            if newton and wm[k] != 0.0:
                rw = wm[k] * r
                s2 += rw
                for i in range(3):
                    gq[i] += rw * diff[i]
        _add_jt_s_j(Jq, S, P, H)
        for i in range(P):
            g[i] += Jq[0, i] * b[0] + Jq[1, i] * b[1] + Jq[2, i] * b[2]
        if newton:
            s2 *= 2.0
            for i in range(3):
                gq[i] *= 2.0
            for i in range(P):
                for j in range(P):
                    C[i, j] += s2 * (
                        Jq[0, i] * Jq[0, j] + Jq[1, i] * Jq[1, j] + Jq[2, i] * Jq[2, j]
                    )
            if planar:
                cy, sy = math.cos(x[2]), math.sin(x[2])
                c22 += gq[0] * (cy * t[0] - sy * t[1]) + gq[1] * (sy * t[0] + cy * t[1])
            else:
                for j in range(3):
                    u = R[0, j] * gq[0] + R[1, j] * gq[1] + R[2, j] * gq[2]  # (R^T gq)_j
                    tr += u * t[j]
                    for i in range(3):
                        tu[i, j] += t[i] * u
    if newton:
        if planar:
            C[2, 2] -= c22
        else:
            for i in range(3):
                for j in range(3):
                    C[3 + i, 3 + j] += 0.5 * (tu[i, j] + tu[j, i])
                C[3 + i, 3 + i] -= tr
    return cost


@_jit
def _cholesky(Mat, L):
    """Lower Cholesky factor of the symmetric Mat [P,P] (its lower triangle) into L; False
    where a pivot is not positive (LAPACK potrf's test: NaN passes, as in numpy)."""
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


@_jit
def _solve_linear(Mat, rhs, out, work):
    """out = Mat^-1 rhs by Gaussian elimination with partial pivoting (LAPACK gesv's LU);
    False where a pivot is exactly 0 (numpy's LinAlgError "Singular matrix")."""
    P = Mat.shape[0]
    for i in range(P):
        for j in range(P):
            work[i, j] = Mat[i, j]
        out[i] = rhs[i]
    for c in range(P):
        piv, best = c, abs(work[c, c])
        for i in range(c + 1, P):
            v = abs(work[i, c])
            if v > best:
                piv, best = i, v
        if work[piv, c] == 0.0:
            return False
        if piv != c:
            for j in range(P):
                work[c, j], work[piv, j] = work[piv, j], work[c, j]
            out[c], out[piv] = out[piv], out[c]
        for i in range(c + 1, P):
            f = work[i, c] / work[c, c]
            if f != 0.0:
                for j in range(c + 1, P):
                    work[i, j] -= f * work[c, j]
                out[i] -= f * out[c]
    for i in range(P - 1, -1, -1):
        v = out[i]
        for j in range(i + 1, P):
            v -= work[i, j] * out[j]
        out[i] = v / work[i, i]
    return True


@_jit
def frame_dop(anchors, tags, wm, planar, height, x, R):
    """`FrameSolver.dop`: sqrt(tr((J^T W J)^-1)) over the position, J the range residual's
    Jacobian at (x, R); inf where the scaled matrix fails its Cholesky factorisation or has a
    diagonal below 1e-5 (or the result is not finite)."""
    M, A = tags.shape[0], anchors.shape[0]
    P = 3 if planar else 6
    H = np.zeros((P, P))
    q = np.empty(3)
    Jq = np.empty((3, P))
    S = np.empty((3, 3))
    drdq = np.empty(3)
    for m in range(M):
        _tag(planar, height, x, R, tags[m], q, Jq)
        S[:, :] = 0.0
        for a in range(A):
            w = wm[m * A + a]
            if w == 0.0:
                continue
            dist2 = 0.0
            for i in range(3):
                drdq[i] = q[i] - anchors[a, i]
                dist2 += drdq[i] * drdq[i]
            dist = math.sqrt(_npmaximum(dist2, 1e-18))
            for i in range(3):
                drdq[i] /= dist
            for i in range(3):
                wd = w * drdq[i]
                for j in range(3):
                    S[i, j] += wd * drdq[j]
        _add_jt_s_j(Jq, S, P, H)
    s = np.empty(P)
    for i in range(P):
        s[i] = 1.0 / math.sqrt(_npmaximum(H[i, i], 1e-30))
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
    # Linv = L^-1 (lower triangular), trace of (Linv^T Linv) s s^T over the position
    Li = np.zeros((P, P))
    for j in range(P):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, P):
            v = 0.0
            for k in range(j, i):
                v -= L[i, k] * Li[k, j]
            Li[i, j] = v / L[i, i]
    n_pos = 2 if planar else 3
    trace = 0.0
    for i in range(n_pos):
        col = 0.0
        for k in range(P):
            col += Li[k, i] * Li[k, i]
        trace += col * s[i] * s[i]
    dop = math.sqrt(_pymax(trace, 0.0))
    return dop if math.isfinite(dop) else math.inf


@_jit
def range_ssr(anchors, tags, d, wm, planar, height, x, R):
    """Sum over the pairs of wm (||q - a|| - d)^2 at (x, R) (`solve`'s rms before the root)."""
    M, A = d.shape
    P = 3 if planar else 6
    q = np.empty(3)
    Jq = np.empty((3, P))
    ssr = 0.0
    for m in range(M):
        _tag(planar, height, x, R, tags[m], q, Jq)
        for a in range(A):
            dist2 = 0.0
            for i in range(3):
                v = q[i] - anchors[a, i]
                dist2 += v * v
            r = math.sqrt(_npmaximum(dist2, 1e-18)) - d[m, a]
            ssr += r * r * wm[m * A + a]
    return ssr


@_jit
def solve_frame(
    anchors,
    tags,
    d,
    wm,
    planar,
    height,
    squared,
    robust,
    scale,
    max_iters,
    tol,
    step_tol,
    lam0,
    x,
    R,
):
    """The Levenberg-Marquardt loop of `FrameSolver.solve` from the state (x, R) (updated in
    place to the final state) -> (dop, range residual sum of squares, iterations).

    anchors [A,3], tags [M,3], d [M,A] (ranges, 0 where unmeasured), wm [M*A] (the mask as
    0 / 1); planar: x = (x, y, yaw) at ``height`` and R [3,3] unused; else x = p and R the
    rotation. ``robust``: 0 none, 1 huber, 2 cauchy (`ROBUST_CODES`)."""
    P = 3 if planar else 6
    newton = squared and robust == 0  # Newton steps: squared residual, no robust loss
    H, g, C = np.empty((P, P)), np.empty(P), np.empty((P, P))
    H2, g2, C2 = np.empty((P, P)), np.empty(P), np.empty((P, P))
    Am, Hl, ApC = np.empty((P, P)), np.empty((P, P)), np.empty((P, P))
    L, work = np.empty((P, P)), np.empty((P, P))
    dx, rhs = np.empty(P), np.empty(P)
    xc, Rc, dR = np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    cost = _evaluate(
        anchors, tags, d, wm, planar, height, squared, robust, scale, newton, x, R, H, g, C
    )
    lam, nu = lam0, 2.0
    it = 0
    while it < max_iters:
        it += 1
        for i in range(P):
            for j in range(P):
                Am[i, j] = H[i, j]
                Hl[i, j] = H[i, j]
        for i in range(P):
            Am[i, i] += lam * _npmaximum(H[i, i], 1e-12) + 1e-12
        if newton:  # Newton where its damped Hessian is positive definite
            for i in range(P):
                for j in range(P):
                    ApC[i, j] = Am[i, j] + C[i, j]
            if _cholesky(ApC, L):
                for i in range(P):
                    for j in range(P):
                        Am[i, j] = ApC[i, j]
                        Hl[i, j] += C[i, j]
        for i in range(P):
            rhs[i] = -g[i]
        if not _solve_linear(Am, rhs, dx, work):
            break
        if planar:
            for i in range(3):
                xc[i] = x[i] + dx[i]
        else:
            for i in range(3):
                xc[i] = x[i] + dx[i]
            _rotvec_to_matrix(dx[3], dx[4], dx[5], dR)
            for i in range(3):
                for j in range(3):
                    Rc[i, j] = R[i, 0] * dR[0, j] + R[i, 1] * dR[1, j] + R[i, 2] * dR[2, j]
        cost2 = _evaluate(
            anchors, tags, d, wm, planar, height, squared, robust, scale, newton, xc, Rc, H2, g2, C2
        )
        better = math.isfinite(cost2) and cost2 < cost
        gdx, dhd = 0.0, 0.0
        for i in range(P):
            gdx += g[i] * dx[i]
            hi = 0.0
            for j in range(P):
                hi += Hl[i, j] * dx[j]
            dhd += dx[i] * hi
        predicted = -(2.0 * gdx + dhd)
        if better:
            rel = (cost - cost2) / _pymax(cost, 1e-30)
            gain = _pymin((cost - cost2) / _pymax(predicted, 1e-300), 10.0)
            for i in range(3):
                x[i] = xc[i]
            if not planar:
                for i in range(3):
                    for j in range(3):
                        R[i, j] = Rc[i, j]
            cost = cost2
            H, H2 = H2, H
            g, g2 = g2, g
            C, C2 = C2, C
            lam = lam * _pymax(1.0 - (2.0 * gain - 1.0) ** 3, 1.0 / 3.0)
            nu = 2.0
        else:
            rel = 0.0
            lam, nu = lam * nu, nu * 2.0
        lam = _pymin(_pymax(lam, 1e-12), 1e9)
        small = True
        for i in range(P):
            if not abs(dx[i]) < step_tol:
                small = False
        if small or (better and rel < tol) or lam >= 1e9:
            break
    dop = frame_dop(anchors, tags, wm, planar, height, x, R)
    ssr = range_ssr(anchors, tags, d, wm, planar, height, x, R)
    return dop, ssr, it
