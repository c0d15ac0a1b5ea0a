"""EKF-CV: a UWB-only extended Kalman filter of position and velocity (a classical peer).

State ``x = [c, v]`` (6): the position ``c`` in W of the tags' reference point (the mean lever
arm ``t_m`` of the tags that range, ``c = p + R t_m``) and its velocity. The rotation ``R`` is
not estimated, so the range model drops each tag's offset from the reference point (unknown in
W without ``R``): with one tag it is exact; with several, those offsets enter as range noise
(the learned noise is fitted on the residuals of this very model, so it includes them). The
reported body position is ``c`` less the lever arm ``R t_m`` at a guessed rotation
(``lever_arm``): ``identity``: ``p = c - t_m``, exact where the body's rotation is the identity,
up to ``2 |t_m,xy|`` off at a yaw of 180 deg; ``vertical`` (default): ``p = c - (0, 0, t_m,z)``,
off by ``|t_m,xy|`` whatever the yaw (exact for level motion when ``t_m,xy = 0``). With one tag
at the body origin (the usual asynchronous radio) both are exact. The reported rotation is the
identity and never scored (``Trajectory.rot_valid`` False).

Motion model: constant velocity, white acceleration of density ``accel_sigma`` (m/s^2/sqrt(Hz))
per axis: ``F = [[I, dt I], [0, I]]``, ``Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]``.

Range model: ``z_ij = |c - a_j| + bias + n``, ``n ~ N(0, sigma^2 + (sigma_per_m d)^2)``. The
filter propagates to each step's time and fuses each of the step's ranges by its own scalar
update (sequentially), so one range per step (an asynchronous radio) and a full synchronous
step are handled alike. Each range is gated by its normalized innovation squared against the
chi-square (1 dof) quantile ``gate_prob``, given the ranges fused before it; with ``huber: k`` a
range whose normalized innovation exceeds ``k`` has its variance inflated by ``|nu| / (k sqrt(s))``
(the ESKF's gate and Huber weight, `nrio.baselines.eskf`).

Planar sequences (``meta.planar`` with a ``meta.height``) hold ``c_z = height + t_m,z`` with zero
variance and no process noise on the z axis: the gain on z and v_z is exactly zero, so the
filter is the 4-state ``[x, y, v_x, v_y]`` filter, run by the same code.

Initialisation: a Gauss-Newton multilateration of the ranges of the first ``init.window``
seconds (the latest range of each tag-anchor pair, from the anchors' centroid), sliding forward
until it has ``init.min_anchors`` anchors and fits them; frames before it carry ULS (as the
ESKF's do, `nrio.baselines.uls.held_steps`), valid where ULS is. It needs no step with
enough ranges, so it works on asynchronous data. Lock-out (the
gate rejected at least ``reinit_fraction`` of the ranges of the last ``reinit_after`` seconds;
1: every one) or divergence restarts the filter from the same multilateration over the window
ending at that step; those frames are invalid.

The loop over steps and ranges runs compiled by numba (about 1 us per range of a synchronous
step, 2 us per step of one range) or, with ``backend="numpy"``, the same code by the interpreter
(about 12 and 30 us). docs/ekf_cv.md has the measured figures.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from nrio.baselines.eskf import RANGE_NOISE, RangeNoise, fit_range_noise, range_residuals
from nrio.baselines.uls import ULS, held_steps
from nrio.data.sequence import Sequence
from nrio.data.trajectory import Trajectory
from nrio.lsq import core as lsq_core
from nrio.lsq.bias import ESTIMATORS as PAIR_BIAS_ESTIMATORS
from nrio.lsq.bias import PairBias

log = logging.getLogger("nrio.ekf_cv")

BACKENDS = ("auto", "numba", "numpy")
LEVER_ARMS = ("vertical", "identity")
# Status per frame (Trajectory.info["status"]), the ESKF's codes where they mean the same.
ST_INIT, ST_OK, ST_NO_RANGES, ST_REINIT, ST_LOST = 0, 1, 2, 3, 4
# Why the filter loop stopped before the end of the sequence.
STOP_END, STOP_LOCKOUT, STOP_DIVERGED = 0, 1, 2
LEAVE_ONE_OUT = 12  # multilateration: ranges up to which outliers are found by leaving each out


# ----------------------------------------------------------------------------- the filter loop
def _filter_steps(
    k_start, t, idx, z, anc, x, P, qd, sigma2, spm2, bias, gate, huber, reinit_after,
    reinit_fraction, out_x, out_P, status, used, rejected, nis,
):  # fmt: skip
    """Run the filter from its state ``(x, P)`` at step ``k_start`` over the following steps.

    For each step: propagate by the constant-velocity model to its time, fuse its ranges
    ``z[idx[k]:idx[k+1]]`` (anchors ``anc``) one scalar update at a time, and write the state,
    covariance, status and counts of that step into the ``out_*`` arrays. ``qd`` [3]: white
    acceleration density per axis (0 on a held axis); ``gate``: NIS threshold (inf: off);
    ``huber``: threshold on the normalized innovation (0: off). ``x`` and ``P`` are updated in
    place. Lock-out: the gate rejected at least ``reinit_fraction`` of the ranges of the last
    ``reinit_after`` seconds (a full window since ``k_start``; 1: every range, and at least one).
    Returns ``(k, why)``: the step at which the filter stopped (locked out or diverged; its
    state is not written, its counts are) and `STOP_*`, or ``(len(t), STOP_END)``.
    """
    T = t.shape[0]
    F = np.eye(6)
    Qs = np.zeros((3, 36))  # Q = (dt, dt^2, dt^3) @ Qs, raveled
    for a in range(3):
        Qs[0, 6 * (a + 3) + a + 3] = qd[a]
        Qs[1, 6 * a + a + 3] = 0.5 * qd[a]
        Qs[1, 6 * (a + 3) + a] = 0.5 * qd[a]
        Qs[2, 6 * a + a] = qd[a] / 3.0
    h = np.zeros(6)
    k_tail = k_start + 1  # first step of the lock-out window
    win_used = 0
    win_rej = 0
    huber2 = huber * huber
    for k in range(k_start + 1, T):
        dt = t[k] - t[k - 1]
        F[0, 3] = dt
        F[1, 4] = dt
        F[2, 5] = dt
        x[:3] += dt * x[3:]
        Q = np.dot(np.array((dt, dt * dt, dt * dt * dt)), Qs).reshape(6, 6)
        P[:, :] = F @ P @ F.T + Q
        n_used = 0
        n_rej = 0
        s_nis = 0.0
        for m in range(idx[k], idx[k + 1]):
            diff = x[:3] - anc[m]
            d = math.sqrt(diff @ diff)
            h[:3] = diff / d
            r = sigma2 + spm2 * d * d
            ph = P @ h
            s = ph @ h + r
            if not s > 0.0:
                return k, STOP_DIVERGED
            nu = z[m] - bias - d
            q = nu * nu / s
            if q > gate:
                n_rej += 1
                continue
            if huber2 > 0.0 and q > huber2:
                s += r * (math.sqrt(q) / huber - 1.0)
            x += ph * (nu / s)
            P -= np.outer(ph, ph) * (1.0 / s)
            n_used += 1
            s_nis += q
        if not (math.isfinite(x.sum() + P.sum()) and P[0, 0] > 0.0 and P[1, 1] > 0.0):
            return k, STOP_DIVERGED
        used[k] = n_used
        rejected[k] = n_rej
        nis[k] = s_nis
        win_used += n_used
        win_rej += n_rej
        while k_tail < k and t[k_tail] <= t[k] - reinit_after + 1e-9:
            win_used -= used[k_tail]
            win_rej -= rejected[k_tail]
            k_tail += 1
        if (
            win_rej > 0
            and win_rej >= reinit_fraction * (win_used + win_rej)
            and t[k] - t[k_start] >= reinit_after - 1e-9
        ):
            return k, STOP_LOCKOUT
        out_x[k] = x
        out_P[k] = P
        status[k] = ST_OK if idx[k + 1] > idx[k] else ST_NO_RANGES
    return T, STOP_END


_filter_steps_jit = lsq_core.jit(_filter_steps)


def resolve_backend(backend: str) -> str:
    """``numba`` or ``numpy`` for ``backend`` (``auto``: numba)."""
    if backend not in BACKENDS:
        raise ValueError(f"ekf_cv: backend {backend!r} not in {BACKENDS}")
    return "numba" if backend == "auto" else backend


# ----------------------------------------------------------------------------- multilateration
def _gauss_newton(p, z, anchors, free, iters):
    """Gauss-Newton iterations of a point ``p`` [3] (in place) on ranges; returns J^T J."""
    JtJ = np.eye(free)
    for _ in range(iters):
        diff = p - anchors
        d = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
        J = diff[:, :free] / d[:, None]
        JtJ = J.T @ J
        damp = 1e-9 * (np.trace(JtJ) + 1e-12) * np.eye(free)
        step = -np.linalg.solve(JtJ + damp, J.T @ (d - z))
        norm = float(np.linalg.norm(step))
        if norm > 5.0:
            step *= 5.0 / norm
        p[:free] += step
        if norm < 1e-7:
            break
    return JtJ


def multilaterate(
    z: np.ndarray,
    anchors: np.ndarray,
    start: np.ndarray,
    free: int = 3,
    iters: int = 20,
    outlier_sigma: float = 0.1,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Gauss-Newton least squares of a point from ranges ``z`` [n] to ``anchors`` [n, 3].

    Starts at ``start`` [3]; ``free`` = 2 holds its z. Steps are limited to 5 m and damped by a
    tiny Levenberg term (coplanar anchors leave z weakly determined). Outliers: while the RMS
    residual exceeds ``3 outlier_sigma`` and more than ``free + 2`` ranges are left, one range
    is dropped and the point solved again: of up to `LEAVE_ONE_OUT` ranges the one whose removal
    fits the others best (an outlier pulls the least-squares point, so its own residual need not
    be the largest), of more the one with the largest residual. Returns (point [3],
    (J^T J)^-1 [free, free] on the ranges kept, RMS residual of the ranges kept); the inverse is
    inf where the geometry is degenerate.
    """
    p = np.array(start, dtype=np.float64)
    JtJ = _gauss_newton(p, z, anchors, free, iters)
    res = np.linalg.norm(p - anchors, axis=1) - z
    while len(z) > free + 2 and np.sqrt(np.mean(res**2)) > 3.0 * outlier_sigma:
        n = len(z)
        if n <= LEAVE_ONE_OUT:
            fits = []
            for i in range(n):
                keep = np.arange(n) != i
                q = p.copy()
                _gauss_newton(q, z[keep], anchors[keep], free, iters)
                r = np.linalg.norm(q - anchors[keep], axis=1) - z[keep]
                fits.append(float(r @ r) if np.isfinite(q).all() else math.inf)
            drop = int(np.argmin(fits))
        else:
            drop = int(np.argmax(np.abs(res)))
        keep = np.arange(n) != drop
        z, anchors = z[keep], anchors[keep]
        JtJ = _gauss_newton(p, z, anchors, free, iters)
        res = np.linalg.norm(p - anchors, axis=1) - z
    try:
        cov = np.linalg.inv(JtJ)
        if not np.isfinite(cov).all() or np.diag(cov).min() <= 0:
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        cov = np.full((free, free), np.inf)
    return p, cov, float(np.sqrt(np.mean(res**2)))


# ----------------------------------------------------------------------------- parameters
@dataclass
class InitOptions:
    """(Re)initialisation by multilateration over a window of ranges (see `EKFCV`)."""

    window: float = 0.5  # s of ranges (the latest of each tag-anchor pair) solved for position
    min_anchors: int | None = None  # distinct anchors needed; None: 3 planar, 4 otherwise
    max_residual: float = 0.5  # m, largest RMS range residual of an accepted solution
    max_dop: float = 10.0  # largest position dilution of precision of an accepted solution
    pos_sigma: float = 0.3  # m, added in quadrature to the solution's std (motion in the window)
    vel_sigma: float = 1.0  # m/s, std of the initial velocity (0)


@dataclass
class Prepared:
    """A sequence's ranges flattened step-major, for the filter loop and the multilateration."""

    z: np.ndarray  # [K] ranges
    anchors: np.ndarray  # [K, 3] their anchors in W
    pair: np.ndarray  # [K] tag index * A + anchor index
    anchor: np.ndarray  # [K] anchor index
    idx: np.ndarray  # [T + 1] ranges of step k: idx[k]:idx[k+1]


def prepare(seq: Sequence) -> Prepared:
    k, i, j = np.nonzero(seq.mask)
    return Prepared(
        np.ascontiguousarray(seq.ranges[k, i, j]),
        np.ascontiguousarray(seq.anchors_w[j]),
        i * seq.num_anchors + j,
        j,
        np.searchsorted(k, np.arange(len(seq.t) + 1)).astype(np.int64),
    )


def mean_lever_arm(seq: Sequence) -> np.ndarray:
    """The reference point in B [3]: the mean lever arm of the tags that have ranges (of all
    tags in a sequence without ranges)."""
    ranging = seq.mask.any(axis=(0, 2))
    return seq.tags_b[ranging].mean(axis=0) if ranging.any() else seq.tags_b.mean(axis=0)


def reference_sequence(seq: Sequence) -> Sequence:
    """``seq`` with every tag at the reference point (`mean_lever_arm`): the filter's range
    model, for fitting its noise on ground truth (`nrio.baselines.eskf.range_residuals`)."""
    mean = np.broadcast_to(mean_lever_arm(seq), seq.tags_b.shape)
    return dataclasses.replace(seq, tags_b=mean.copy())


# ----------------------------------------------------------------------------- the method
class EKFCV:
    """The UWB-only constant-velocity EKF as an nrio method (``nrio-eval method=ekf_cv``).

    Args:
        name: method name (metric keys ``<name>/<split>/...``).
        accel_sigma: white-acceleration process noise, m/s^2/sqrt(Hz) per axis.
        range_noise: ``config`` (``range_sigma``, ``range_sigma_per_m``, ``range_bias``) or
            ``learned`` (fitted on the training split's residuals of the range model against
            ground truth in `fit`, `nrio.baselines.eskf.fit_range_noise`).
        range_sigma, range_sigma_per_m, range_bias: m, m/m, m (``range_noise: config``).
        learn_bias: with ``learned``, also fit a constant range bias (else 0).
        pair_bias: ``mean`` / ``median`` (or ``installation``): remove a constant bias per
            tag-anchor pair fitted on the training split (`nrio.lsq.bias.PairBias`) from every
            range before the noise is learned or the filter runs; None: off.
        gate_prob: chi-square (1 dof) probability of the per-range gate; None or >= 1: off.
        huber: Huber threshold on the normalized innovation; None: Gaussian update.
        init: `InitOptions` fields.
        reinit_after: s of ranges (nearly) all rejected after which the filter restarts.
        reinit_fraction: the fraction of the ranges of those ``reinit_after`` seconds that the
            gate must have rejected (1: every one).
        lever_arm: ``vertical`` | ``identity``: the rotation at which the mean lever arm is
            taken off the reference point for the reported body position (module docstring).
        backend: ``auto`` | ``numba`` | ``numpy``: what runs the per-range loop.
    """

    def __init__(
        self,
        name: str = "ekf_cv",
        accel_sigma: float = 1.0,
        range_noise: str = "learned",
        range_sigma: float = 0.1,
        range_sigma_per_m: float = 0.003,
        range_bias: float = 0.1,
        learn_bias: bool = True,
        pair_bias: str | None = None,
        gate_prob: float | None = 0.99,
        huber: float | None = 1.5,
        init: dict | None = None,
        reinit_after: float = 2.0,
        reinit_fraction: float = 0.9,
        lever_arm: str = "vertical",
        backend: str = "auto",
    ):
        if range_noise not in RANGE_NOISE:
            raise ValueError(f"ekf_cv: range_noise {range_noise!r} not in {RANGE_NOISE}")
        if not float(accel_sigma) > 0:
            raise ValueError(f"ekf_cv: accel_sigma must be positive, got {accel_sigma!r}")
        if not float(range_sigma) > 0 or float(range_sigma_per_m) < 0:
            raise ValueError(
                f"ekf_cv: range_sigma must be positive and range_sigma_per_m >= 0, got "
                f"{range_sigma!r}, {range_sigma_per_m!r}"
            )
        if gate_prob is not None and not 0 < float(gate_prob):
            raise ValueError(f"ekf_cv: gate_prob must be in (0, 1] or null, got {gate_prob!r}")
        if huber is not None and not float(huber) > 0:
            raise ValueError(f"ekf_cv: huber threshold must be positive or null, got {huber!r}")
        if pair_bias is not None and pair_bias not in PAIR_BIAS_ESTIMATORS:
            raise ValueError(
                f"ekf_cv: pair_bias {pair_bias!r} not in {PAIR_BIAS_ESTIMATORS} (or null)"
            )
        if not float(reinit_after) > 0:
            raise ValueError(f"ekf_cv: reinit_after must be positive, got {reinit_after!r}")
        if not 0 < float(reinit_fraction) <= 1:
            raise ValueError(f"ekf_cv: reinit_fraction must be in (0, 1], got {reinit_fraction!r}")
        if lever_arm not in LEVER_ARMS:
            raise ValueError(f"ekf_cv: lever_arm {lever_arm!r} not in {LEVER_ARMS}")
        init = dict(init or {})
        unknown = sorted(set(init) - {f.name for f in dataclasses.fields(InitOptions)})
        if unknown:
            raise ValueError(f"ekf_cv: unknown init option(s) {unknown}")
        self.init = InitOptions(**init)
        if not self.init.window > 0:
            raise ValueError(f"ekf_cv: init.window must be positive, got {self.init.window!r}")
        self.name = name
        self.accel_sigma = float(accel_sigma)
        self.range_noise = range_noise
        self.noise = RangeNoise(float(range_sigma), float(range_sigma_per_m), float(range_bias))
        self.learn_bias = bool(learn_bias)
        self.pair_bias = PairBias(pair_bias) if pair_bias else None
        self.gate = (
            math.inf if gate_prob is None or gate_prob >= 1 else float(chi2.ppf(gate_prob, 1))
        )
        self.huber = None if huber is None else float(huber)
        self.reinit_after = float(reinit_after)
        self.reinit_fraction = float(reinit_fraction)
        self.lever_arm = lever_arm
        self.backend = resolve_backend(backend)
        self.fitted = not self.needs_training

    @property
    def needs_training(self) -> bool:
        return self.range_noise == "learned" or self.pair_bias is not None

    def fit(self, train: list[Sequence]) -> EKFCV:
        """Fit the pair biases and / or the range noise on the training sequences."""
        if self.pair_bias is not None:
            self.pair_bias.fit(train)
            train = [self.pair_bias.corrected(s) for s in train]
        if self.range_noise == "learned":
            for seq in train:
                if not seq.has_gt:
                    raise ValueError(
                        f"ekf_cv: learned range noise needs ground truth ({seq.name!r} has none)"
                    )
            res, dist = range_residuals([reference_sequence(s) for s in train])
            self.noise = fit_range_noise(res, dist, fit_bias=self.learn_bias)
            log.info("ekf_cv: range noise learned on %d ranges: %s", len(res), self.noise)
        self.fitted = True
        return self

    # ------------------------------------------------------------------------ estimate
    def estimate(self, seq: Sequence) -> Trajectory:
        """Filter one sequence: a position per step, identity rotations (`rot_valid` False)."""
        if not self.fitted:
            raise RuntimeError(f"{self.name}: call fit() on the training sequences first")
        if self.pair_bias is not None:
            seq = self.pair_bias.corrected(seq)
        prep = prepare(seq)
        T = len(seq.t)
        lever = mean_lever_arm(seq)
        planar = bool(seq.meta.planar and seq.meta.height is not None)
        ref_z = float(seq.meta.height) + lever[2] if planar else None
        out_x = np.zeros((T, 6))
        out_P = np.zeros((T, 6, 6))
        status = np.full(T, ST_INIT, dtype=np.int8)
        used = np.zeros(T, dtype=np.int32)
        rejected = np.zeros(T, dtype=np.int32)
        nis = np.zeros(T)
        valid = np.zeros(T, dtype=bool)
        noise = self.noise
        qd = np.full(3, self.accel_sigma**2)
        if planar:
            qd[2] = 0.0
        run = _filter_steps_jit if self.backend == "numba" else _filter_steps
        huber = 0.0 if self.huber is None else self.huber

        k1 = int(np.searchsorted(seq.t, seq.t[0] + self.init.window + 1e-9)) - 1
        k, state = self._initialise(seq, prep, max(k1, 0), ref_z)
        if state is None:
            log.warning("ekf_cv: %s: never enough ranges to initialise", seq.name)
            centre = seq.anchors_w.mean(axis=0) - self.body_offset(lever)
            if planar:
                centre[2] = seq.meta.height
            poses = np.tile(np.concatenate([centre, [0.0, 0.0, 0.0, 1.0]]), (T, 1))
            info = {"status": status, "num_ranges": np.diff(prep.idx).astype(np.int32)}
            return Trajectory(seq.t, poses, valid, info, rot_valid=np.zeros(T, dtype=bool))
        x, P = state
        k_first = k
        out_x[k], out_P[k], status[k], valid[k] = x, P, ST_OK, True
        while k < T:
            k_stop, why = run(
                k, seq.t, prep.idx, prep.z, prep.anchors, x, P, qd, noise.sigma**2,
                noise.sigma_per_m**2, noise.bias, self.gate, huber, self.reinit_after,
                self.reinit_fraction, out_x, out_P, status, used, rejected, nis,
            )  # fmt: skip
            valid[k + 1 : k_stop] = True
            if k_stop >= T:
                break
            log.info(
                "ekf_cv: %s: %s at t=%.2f s; restarting",
                seq.name,
                "lock-out" if why == STOP_LOCKOUT else "divergence",
                seq.t[k_stop],
            )
            k_re, state = self._initialise(seq, prep, k_stop, ref_z)
            lost_to = T if state is None else k_re
            out_x[k_stop:lost_to] = out_x[k_stop - 1]
            out_P[k_stop:lost_to] = out_P[k_stop - 1]
            status[k_stop:lost_to] = ST_LOST
            if state is None:
                break
            k = k_re
            x, P = state
            out_x[k], out_P[k], status[k] = x, P, ST_REINIT
        poses = np.zeros((T, 7))
        poses[:, :3] = out_x[:, :3] - self.body_offset(lever)
        if planar:
            poses[:, 2] = seq.meta.height
        poses[:, 6] = 1.0
        if k_first:  # before the start: ULS (on held ranges if asynchronous), as the ESKF
            uls = ULS(residual="range").estimate(held_steps(seq.time_slice(0, k_first + 1)))
            poses[:k_first, :3] = uls.poses[:k_first, :3]
            valid[:k_first] = uls.valid[:k_first]
        info = {
            "status": status,
            "num_ranges": np.diff(prep.idx).astype(np.int32),
            "num_used": used,
            "num_rejected": rejected,
            "nis": nis,
            "velocity": out_x[:, 3:].copy(),
            "cov": out_P,  # [T, 6, 6] covariance of (c, v); 0 before the start
        }
        return Trajectory(seq.t, poses, valid, info, rot_valid=np.zeros(T, dtype=bool))

    def body_offset(self, lever: np.ndarray) -> np.ndarray:
        """The reference point minus the body origin, as ``lever_arm`` guesses it [3]."""
        return lever if self.lever_arm == "identity" else np.array([0.0, 0.0, lever[2]])

    # -------------------------------------------------------------------- initialisation
    def _initialise(self, seq: Sequence, prep: Prepared, k_from: int, ref_z: float | None):
        """The first step ``k >= k_from`` whose window of ranges multilaterates, and the state
        there: ``(k, (x, P))``, or ``(len(t), None)`` if no window does."""
        o, t, noise = self.init, seq.t, self.noise
        planar = ref_z is not None
        free = 2 if planar else 3
        min_anchors = o.min_anchors if o.min_anchors is not None else free + 1
        centroid = seq.anchors_w.mean(axis=0)
        start = centroid.copy()
        if planar:
            start[2] = ref_z
        else:
            # Off the anchors' plane on the body's side (below when unknown): Gauss-Newton
            # started on the plane of coplanar anchors has no gradient in z.
            start[2] += 1.0 if seq.meta.side == 1.0 else -1.0
        for k in range(k_from, len(t)):
            if prep.idx[k + 1] == prep.idx[k] and k > k_from:
                continue  # nothing new in the window since the last try
            k0 = int(np.searchsorted(t, t[k] - o.window - 1e-9, side="right"))
            k0 = min(k0, k)
            sel = np.arange(prep.idx[k0], prep.idx[k + 1])[::-1]
            if len(sel) == 0:
                continue
            _, first = np.unique(prep.pair[sel], return_index=True)
            sel = sel[first]  # the latest range of each tag-anchor pair
            if len(np.unique(prep.anchor[sel])) < min_anchors:
                continue
            z = prep.z[sel] - noise.bias
            c, cov, rms = multilaterate(
                z, prep.anchors[sel], start, free, outlier_sigma=noise.sigma
            )
            dop = math.sqrt(float(np.trace(cov)))
            if not (rms <= o.max_residual and dop <= o.max_dop and np.isfinite(c).all()):
                continue
            r = noise.sigma**2 + (noise.sigma_per_m * float(np.mean(z))) ** 2
            P = np.zeros((6, 6))
            P[:free, :free] = r * cov + o.pos_sigma**2 * np.eye(free)
            for a in range(free):
                P[3 + a, 3 + a] = o.vel_sigma**2
            x = np.zeros(6)
            x[:3] = c
            return k, (x, np.ascontiguousarray(P))
        return len(t), None
