"""One-frame least squares in numpy: the online counterpart of `nrio.lsq.uls.solve_poses`.

`solve_poses` is built for many frames at once; on a single frame torch's per-call overhead
dominates (about 5 ms a call). Online methods that solve one step at a time from the previous
estimate (ULS-kNN, a streaming localizer) use `FrameSolver`: the same parameterisation (planar
x, y, yaw at a known height, or position + rotation updated on the right by a rotation vector),
residuals, robust losses, Newton steps for the squared residual, Nielsen damping, stopping rules
and status flags, checked against `solve_poses` in tests/baselines/test_knn.py and
tests/models/test_fast_paths.py.

Backends. Each Levenberg-Marquardt iteration costs about 0.1 ms of numpy call overhead; with
numba installed (``pip install numba``, or ``pip install nrio[fast]``) `FrameSolver.solve` runs
the whole loop, and the dilution of precision and the residual check after it, in one compiled
call (`nrio.lsq._frame_jit`) with the same iterates (results agree with numpy to rounding).
``FrameSolver(..., backend=...)`` picks it: "auto" (the default: numba where importable, else
numpy), "numba" (ImportError without numba) or "numpy" (the reference code below). The
environment variable ``NRIO_FRAME_BACKEND`` (numpy | numba | auto) replaces "auto", e.g.
``NRIO_FRAME_BACKEND=numpy`` switches the compiled path off everywhere. The first compiled
call compiles (a few seconds) or loads numba's cache from ``nrio/lsq/__pycache__``.
"""

from __future__ import annotations

import math
import os

import numpy as np

from nrio.geometry.poses import quat_to_yaw
from nrio.lsq import _frame_jit
from nrio.lsq.uls import (
    LM_DAMPING0,
    STATUS_DEGENERATE,
    STATUS_INCONSISTENT,
    STATUS_OK,
    STATUS_TOO_FEW,
    check_min_anchors,
    check_options,
    rotation_observable,
)

BACKENDS = ("auto", "numba", "numpy")
BACKEND_ENV = "NRIO_FRAME_BACKEND"


def resolve_backend(backend: str = "auto") -> str:
    """The backend, "numba" or "numpy", that ``backend`` names for a `FrameSolver`: "auto"
    reads ``NRIO_FRAME_BACKEND`` (unset or "auto": numba where importable)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown FrameSolver backend {backend!r}; choose one of {BACKENDS}")
    if backend == "auto":
        env = os.environ.get(BACKEND_ENV, "").strip().lower() or "auto"
        if env not in BACKENDS:
            raise ValueError(
                f"unknown {BACKEND_ENV}={os.environ[BACKEND_ENV]!r}; choose one of {BACKENDS}"
            )
        backend = env
    if backend == "auto":
        return "numba" if _frame_jit.AVAILABLE else "numpy"
    if backend == "numba" and not _frame_jit.AVAILABLE:
        raise ImportError(
            "FrameSolver backend 'numba' needs numba: pip install numba (or the 'fast' extra, "
            "pip install nrio[fast]), or use backend='numpy'"
        )
    return backend


def _skew(v: np.ndarray) -> np.ndarray:
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, R = I + a [w]x + b [w]x^2, written out on Python floats (one small
    numpy array instead of a dozen 3x3 operations: this runs once per LM iteration)."""
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    th2 = x * x + y * y + z * z
    if th2 < 1e-8:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    return np.array(
        [
            [1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
            [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
            [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)],
        ]
    )


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _matrix_to_quat(R: np.ndarray) -> np.ndarray:
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2 * math.sqrt(tr + 1)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2 * math.sqrt(1 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2 * math.sqrt(1 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2 * math.sqrt(1 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q  # the sign convention of `pr_to_poses`: qw >= 0


class FrameSolver:
    """Levenberg-Marquardt on one frame, mirroring `nrio.lsq.uls.solve_poses` in numpy.

    Planar state: x, y, yaw at ``height``; 6-DoF: position and rotation matrix, updated on the
    right by a rotation vector. Returns the pose [7], the status, the number of ranges and
    the position dilution of precision, with the same flags as `solve_poses`. ``backend``:
    "auto", "numba" or "numpy" (module docstring); ``self.backend`` is the one in use.
    ``rotation`` as in `solve_poses`: False (or None with tags that cannot fix the rotation)
    solves the position alone at the initial pose's rotation, in numpy (the compiled loop
    solves full poses only).
    """

    def __init__(
        self,
        anchors_w: np.ndarray,
        tags_b: np.ndarray,
        *,
        planar: bool,
        height: float | None,
        residual: str,
        robust: str | None,
        robust_scale: float,
        max_dop: float,
        max_residual: float = 1.0,
        min_anchors: int = 0,
        max_iters: int = 30,
        tol: float = 1e-8,
        step_tol: float = 1e-5,
        backend: str = "auto",
        rotation: bool | None = None,
    ):
        check_options(residual, robust, planar, height)
        check_min_anchors(min_anchors)
        self.rotation = rotation_observable(tags_b, planar) if rotation is None else rotation
        self.backend = resolve_backend(backend) if self.rotation else "numpy"
        self.max_residual, self.min_anchors = max_residual, min_anchors
        self.anchors, self.tags = anchors_w, tags_b
        self.planar, self.height = planar, height
        self.residual, self.robust, self.scale = residual, robust, robust_scale
        self.max_dop, self.max_iters, self.tol, self.step_tol = max_dop, max_iters, tol, step_tol
        self.dof = (3 if planar else 6) if self.rotation else (2 if planar else 3)
        self.tags_skew = _skew(tags_b)  # [M,3,3]
        self._J0 = np.zeros((len(tags_b), 3, self.dof))
        self._J0[:, 0, 0] = self._J0[:, 1, 1] = 1.0
        if not planar:
            self._J0[:, 2, 2] = 1.0
        self._zeros = np.zeros((len(tags_b), len(anchors_w)))
        if self.backend == "numba":  # the compiled loop's operands, float64 and contiguous
            self._anchors64 = np.ascontiguousarray(anchors_w, dtype=np.float64)
            self._tags64 = np.ascontiguousarray(tags_b, dtype=np.float64)
            self._unused_R = np.eye(3)  # planar: the kernel's rotation operand, not read

    # state <-> pose
    def to_state(self, pose: np.ndarray):
        if self.planar:
            return np.array([pose[0], pose[1], float(quat_to_yaw(pose[3:7]))])
        return (pose[:3].copy(), _quat_to_matrix(pose[3:7]))

    def to_pose(self, st) -> np.ndarray:
        if self.planar:
            h = 0.5 * st[2]
            return np.array([st[0], st[1], self.height, 0.0, 0.0, math.sin(h), math.cos(h)])
        return np.concatenate([st[0], _matrix_to_quat(st[1])])

    def _step(self, st, dx):
        if self.planar:
            return st + (dx if self.rotation else np.append(dx, 0.0))
        if not self.rotation:
            return (st[0] + dx, st[1])
        return (st[0] + dx[:3], st[1] @ rotvec_to_matrix(dx[3:]))

    def _tags(self, st, jac: bool = True):
        """Tag positions q [M,3] in W and (if ``jac``) dq/dx [M,3,P]."""
        if self.planar:
            c, s = math.cos(st[2]), math.sin(st[2])
            R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            q = self.tags @ R.T + np.array([st[0], st[1], self.height])
            if not jac:
                return q, None
            J = self._J0.copy()
            if self.rotation:
                J[:, :, 2] = self.tags @ np.array([[-s, -c, 0.0], [c, -s, 0.0], [0, 0, 0.0]]).T
            return q, J
        p, R = st
        q = self.tags @ R.T + p
        if not jac:
            return q, None
        J = self._J0.copy()
        if self.rotation:
            J[:, :, 3:] = -R @ self.tags_skew  # d(R exp(w) t)/dw = -R [t]x
        return q, J

    def _residuals(self, st, d, jac: bool, residual: str | None = None, newton_w=None):
        """Residuals r [M*A] (all pairs; the caller weights the unmeasured ones by 0), their
        Jacobian [M*A,P] (if ``jac``) and, with ``newton_w`` [M*A] for the squared residual,
        the Newton terms [P,P] of `nrio.lsq.uls._newton_terms` (else None)."""
        q, Jq = self._tags(st, jac)
        diff = q[:, None, :] - self.anchors[None]  # [M,A,3]
        dist2 = (diff * diff).sum(-1)
        squared = (residual or self.residual) == "squared"
        if squared:
            r = dist2 - d * d
            drdq = 2.0 * diff if jac else None
        else:
            dist = np.sqrt(np.maximum(dist2, 1e-18))
            r = dist - d
            drdq = diff / dist[..., None] if jac else None
        if not jac:
            return r.reshape(-1), None, None
        J = (drdq @ Jq).reshape(-1, self.dof)  # [M*A,P]
        if newton_w is None or not squared:
            return r.reshape(-1), J, None
        rw = newton_w.reshape(r.shape) * r
        s2 = 2 * rw.sum(1)  # [M]: 2 sum_a w r, the curvature of the squared residual in q
        gq = 2 * (rw[..., None] * diff).sum(1)  # [M,3] sum_a w r dr/dq
        C = (Jq * s2[:, None, None]).reshape(-1, self.dof).T @ Jq.reshape(-1, self.dof)
        if not self.rotation:  # q is linear in the position: no curvature of q
            pass
        elif self.planar:
            t = self.tags
            c, sn = math.cos(st[2]), math.sin(st[2])
            C[2, 2] -= float(gq[:, 0] @ (c * t[:, 0] - sn * t[:, 1]))
            C[2, 2] -= float(gq[:, 1] @ (sn * t[:, 0] + c * t[:, 1]))
        else:
            u = gq @ st[1]  # R^T gq per tag, in B
            tu = self.tags.T @ u
            C[3:, 3:] += 0.5 * (tu + tu.T) - float((u * self.tags).sum()) * np.eye(3)
        return r.reshape(-1), J, C

    def _robust(self, r):
        if self.robust is None:
            return None, r * r
        a = np.abs(r) / self.scale
        if self.robust == "huber":
            w = np.where(a <= 1, 1.0, 1.0 / np.maximum(a, 1e-12))
            rho = np.where(a <= 1, r * r, self.scale**2 * (2 * a - 1))
        else:
            w = 1.0 / (1.0 + a * a)
            rho = self.scale**2 * np.log1p(a * a)
        return w, rho

    def tags_w(self, pose: np.ndarray) -> np.ndarray:
        """Tag positions [M,3] in W of a pose [7]."""
        return self._tags(self.to_state(pose), jac=False)[0]

    def range_ssr(self, pose: np.ndarray, ranges: np.ndarray, mask: np.ndarray) -> float:
        """Sum over the valid ranges of the squared range residual ||q - a|| - d (m^2)."""
        d = np.where(mask, ranges, 0.0)
        if self.backend == "numba":
            x, R, height = self._kernel_state(self.to_state(pose))
            wm = mask.reshape(-1).astype(float)
            d = np.ascontiguousarray(d, dtype=np.float64)
            return _frame_jit.range_ssr(
                self._anchors64, self._tags64, d, wm, bool(self.planar), height, x, R
            )
        r, _, _ = self._residuals(self.to_state(pose), d, jac=False, residual="range")
        return float((r * r) @ mask.reshape(-1))

    def dop(self, st, wm) -> float:
        """sqrt(tr((J^T J)^-1)) over the position of the range residual (inf if singular)."""
        _, J, _ = self._residuals(st, self._zeros, jac=True, residual="range")
        H = (J * wm[:, None]).T @ J
        s = 1.0 / np.sqrt(np.maximum(H.diagonal(), 1e-30))
        Hs = H * s[:, None] * s[None, :] + 1e-12 * np.eye(self.dof)
        try:
            L = np.linalg.cholesky(Hs)
        except np.linalg.LinAlgError:
            return math.inf
        if L.diagonal().min() < 1e-5:
            return math.inf
        Linv = np.linalg.inv(L)
        Hinv = (Linv.T @ Linv) * s[:, None] * s[None, :]
        n_pos = 2 if self.planar else 3
        dop = math.sqrt(max(float(np.trace(Hinv[:n_pos, :n_pos])), 0.0))
        return dop if math.isfinite(dop) else math.inf

    def solve(self, ranges: np.ndarray, mask: np.ndarray, init: np.ndarray):
        """One frame: ranges, mask [M, A], initial pose [7] -> (pose [7], status, n, dop)."""
        n = int(mask.sum())
        st = self.to_state(init)
        if n < self.dof or int(mask.any(0).sum()) < self.min_anchors:  # nothing to solve
            return self.to_pose(st), STATUS_TOO_FEW, n, math.inf
        # float64 before squaring: float32 ranges would lose precision in d * d
        d = np.where(mask, np.asarray(ranges, dtype=np.float64), 0.0)
        wm = mask.reshape(-1).astype(float)
        if self.backend == "numba":
            st, dop, ssr = self._solve_numba(st, d, wm)
        else:
            st = self._iterate(st, d, wm)
            dop = self.dop(st, wm)
            r, _, _ = self._residuals(st, d, jac=False, residual="range")
            ssr = float((r * r) @ wm)
        rms = math.sqrt(ssr / max(n, 1))
        status = STATUS_OK
        if not rms <= self.max_residual:
            status = STATUS_INCONSISTENT
        if not dop <= self.max_dop:
            status = STATUS_DEGENERATE
        return self.to_pose(st), status, n, dop

    def _solve_numba(self, st, d, wm):
        """`_iterate`, `dop` and the range residual's sum of squares, compiled."""
        x, R, height = self._kernel_state(st)  # the kernel updates x and R in place
        dop, ssr, _ = _frame_jit.solve_frame(
            self._anchors64,
            self._tags64,
            np.ascontiguousarray(d),
            wm,
            bool(self.planar),
            height,
            self.residual == "squared",
            _frame_jit.ROBUST_CODES[self.robust],
            float(self.scale),
            int(self.max_iters),
            float(self.tol),
            float(self.step_tol),
            LM_DAMPING0,
            x,
            R,
        )
        return (x if self.planar else (x, R)), dop, ssr

    def _kernel_state(self, st):
        """A state as the kernels' operands (x, R, height): float64 and contiguous, the one
        compiled signature (copies only for other inputs, e.g. from a float32 pose)."""
        if self.planar:
            x, R, height = st, self._unused_R, float(self.height)
        else:
            (x, R), height = st, 0.0
        x = np.ascontiguousarray(x, dtype=np.float64)
        return x, np.ascontiguousarray(R, dtype=np.float64), height

    def _iterate(self, st, d, wm):
        """The Levenberg-Marquardt loop in numpy from the state ``st`` -> the final state."""
        # Residuals and Jacobian are evaluated once per candidate and kept when it is
        # accepted: the same iterates as `solve_poses`, one evaluation per iteration.
        newton_w = wm if self.robust is None else None  # Newton steps: squared, no robust loss
        r, J, C = self._residuals(st, d, jac=True, newton_w=newton_w)
        w_r, rho = self._robust(r)
        cost = float(rho @ wm)
        lam, nu = LM_DAMPING0, 2.0
        diag_idx = np.arange(self.dof)
        for _ in range(self.max_iters):
            w = wm if w_r is None else w_r * wm
            Jw = J * w[:, None]
            H, g = Jw.T @ J, Jw.T @ r
            A = H.copy()
            A[diag_idx, diag_idx] += lam * np.maximum(H.diagonal(), 1e-12) + 1e-12
            if C is not None:  # Newton where its damped Hessian is positive definite
                try:
                    np.linalg.cholesky(A + C)
                    A, H = A + C, H + C
                except np.linalg.LinAlgError:
                    pass
            try:
                dx = np.linalg.solve(A, -g)
            except np.linalg.LinAlgError:
                break
            cand = self._step(st, dx)
            r2, J2, C2 = self._residuals(cand, d, jac=True, newton_w=newton_w)
            w_r2, rho2 = self._robust(r2)
            cost2 = float(rho2 @ wm)
            better = math.isfinite(cost2) and cost2 < cost
            rel = (cost - cost2) / max(cost, 1e-30)
            predicted = -(2 * float(g @ dx) + float(dx @ H @ dx))
            gain = min((cost - cost2) / max(predicted, 1e-300), 10.0)
            if better:
                st, cost, r, J, C, w_r = cand, cost2, r2, J2, C2, w_r2
                lam = lam * max(1 - (2 * gain - 1) ** 3, 1 / 3)
                nu = 2.0
            else:
                lam, nu = lam * nu, nu * 2
            lam = min(max(lam, 1e-12), 1e9)
            if np.abs(dx).max() < self.step_tol or (better and rel < self.tol) or lam >= 1e9:
                break
        return st
