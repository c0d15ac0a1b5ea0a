"""ESKF: a tightly-coupled error-state Kalman filter of UWB ranges and an IMU (a classical peer).

Nominal state: position ``p`` and velocity ``v`` of B in W, attitude ``R`` (B to W), accelerometer
and gyroscope biases ``b_a``, ``b_g``. Error state (15): ``[dp, dtheta, dv, db_a, db_g]`` with the
attitude error in W (``R_true = Exp(dtheta) R``), so that the two blocks a range observes
(position, attitude) come first and the error dynamics have no angular-rate term.

IMU model (the simulator's, docs/simulator.md): ``f = R^T (a - g) + b_a + n_a``,
``w = omega + b_g + n_g``, ``g = (0, 0, -gravity)``, biases random walks. Between two UWB steps the
nominal state is integrated over the IMU samples (trapezoidal samples, a second-order
coning-corrected rotation vector, exact position for piecewise-constant acceleration); the
covariance is propagated once per UWB step with the third-order transition matrix of the
interval's mean specific force and attitude and a trapezoidal process noise.

Range model: ``z_ij = |p + R t_i - a_j| + bias + n``, ``n ~ N(0, sigma^2 + (sigma_per_m d)^2)``, one
scalar measurement per tag-anchor range with the tag's lever arm ``t_i``. Each range is gated by
its normalized innovation squared against the chi-square quantile ``gate_prob`` (1 dof); an
optional Huber weight inflates the variance of ranges whose normalized innovation exceeds
``huber``. Two update modes give the same posterior for the same accepted ranges:

- ``batch`` (default): gate and Huber-weight every range on its innovation variance at the
  prior, then fuse the accepted ones at once in information form on the 6-dim observed block
  (``Y = H^T W H``, no m x m inverse); the cost does not depend on the number of ranges;
- ``sequential``: the textbook loop, one scalar update per range on the full covariance, each
  gated on its innovation variance given the ranges fused before it (slower in numpy: see
  docs/eskf.md for measured timings).

Anchors enter and leave through the step's mask: every step fuses whatever ranges it has. The
filter starts after ``init.window`` seconds with enough ULS solutions: position (and velocity)
from ULS over the window, roll and pitch from the mean specific force (gravity), yaw from ULS, the
gyroscope bias from the window's mean rate when it is static. Before that, frames carry ULS. If
the filter diverges (non-finite state, an innovation covariance that is not positive definite,
or every range rejected for ``reinit_after`` seconds), it restarts from that step's ULS
solution; those frames are flagged invalid.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from nrio.baselines.uls import HOLD_S, ULS, held_steps
from nrio.data.sequence import Sequence
from nrio.data.trajectory import Trajectory
from nrio.geometry.poses import tag_positions_w
from nrio.lsq.bias import PairBias
from nrio.lsq.core import rotvec_to_matrix

log = logging.getLogger("nrio.eskf")

GRAVITY = 9.81
UPDATES = ("batch", "sequential")
RANGE_NOISE = ("config", "learned")
# Error-state layout.
P_, TH, V_, BA, BG = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
N_OBS = 6  # ranges observe [dp, dtheta]
# Status per frame (Trajectory.info["status"]).
ST_ULS, ST_OK, ST_NO_RANGES, ST_REINIT, ST_LOST = 0, 1, 2, 3, 4
_LEVI = np.zeros((3, 3, 3))
_LEVI[0, 1, 2] = _LEVI[1, 2, 0] = _LEVI[2, 0, 1] = 1.0
_LEVI[0, 2, 1] = _LEVI[2, 1, 0] = _LEVI[1, 0, 2] = -1.0
_LEVI9 = np.ascontiguousarray(_LEVI.reshape(3, 9).T)  # cross(a, b) = (a b^T).ravel() @ _LEVI9


def _cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of [n, 3] arrays (faster than np.cross on small arrays)."""
    return (a[:, :, None] * b[:, None, :]).reshape(-1, 9) @ _LEVI9


def _rotate_rows(phi: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` rotated by the rotation vectors ``phi`` [n, 3].

    Rodrigues, ``R v = v + a phi x v + b phi x (phi x v)``, with ``a = sin t / t ~ 1 - t^2 / 6``
    and ``b = (1 - cos t) / t^2 ~ 1/2``: relative error below t^4 / 24 (4e-6 at 0.1 rad, the
    rotation of a body at 1 rad/s over a 10 Hz interval); rows beyond 0.3 rad use scipy.
    """
    t2 = (phi * phi).sum(axis=1)
    if t2.max() > 0.09:
        return Rotation.from_rotvec(phi).apply(v)
    c = _cross_rows(phi, v)
    return v + (1.0 - t2 * (1.0 / 6.0))[:, None] * c + 0.5 * _cross_rows(phi, c)


# ----------------------------------------------------------------------------- parameters
@dataclass
class ImuNoise:
    """Continuous-time IMU noise (the simulator's conf/scene/*.yaml ``imu`` block by default).

    Densities: accel m/s^2/sqrt(Hz), gyro rad/s/sqrt(Hz); bias random walks m/s^3/sqrt(Hz) and
    rad/s^2/sqrt(Hz); ``*_bias_init``: prior std of the turn-on biases (m/s^2, rad/s).
    """

    accel_noise_density: float = 2.0e-3
    gyro_noise_density: float = 1.7e-4
    accel_bias_random_walk: float = 3.0e-3
    gyro_bias_random_walk: float = 2.0e-5
    accel_bias_init: float = 0.03
    gyro_bias_init: float = 2.0e-3

    def qc(self) -> np.ndarray:
        """Diagonal of the continuous noise density in the error-state layout [15]."""
        return np.concatenate(
            [
                np.zeros(3),
                np.full(3, self.gyro_noise_density**2),
                np.full(3, self.accel_noise_density**2),
                np.full(3, self.accel_bias_random_walk**2),
                np.full(3, self.gyro_bias_random_walk**2),
            ]
        )


@dataclass
class RangeNoise:
    """Range error model: ``z = d + bias + N(0, sigma^2 + (sigma_per_m d)^2)`` (metres)."""

    sigma: float = 0.1
    sigma_per_m: float = 0.003
    bias: float = 0.1


@dataclass
class InitOptions:
    """Initialisation from ULS over a short window (see `ESKF`)."""

    window: float = 0.8  # s of ULS solutions (and IMU) used to start the filter
    min_frames: int = 5  # valid ULS solutions needed in the window
    static_accel_std: float = 0.1  # m/s^2: per-axis std of the specific force below which ...
    static_gyro_std: float = 0.01  # rad/s: ... and of the rate below which the window is static
    pos_sigma_floor: float = 0.1  # m, added in quadrature to the ULS spread over the window
    vel_sigma_static: float = 0.05  # m/s
    vel_sigma_moving: float = 0.5  # m/s
    tilt_sigma_static: float = 0.02  # rad, roll / pitch from the accelerometer at rest ...
    tilt_sigma_moving: float = 0.1  # rad, ... and under low dynamics (acceleration ignored)
    yaw_sigma_floor: float = 0.05  # rad, added in quadrature to the ULS yaw spread
    reinit_pos_sigma: float = 0.3  # m, position std after a restart from one ULS solution
    reinit_vel_sigma: float = 1.0  # m/s
    # Tags that cannot fix the rotation (one tag, tags on a line): the yaw is unknown at the
    # start, so the filter is started from each of ``yaw_hypotheses`` yaws and run over the
    # next ``yaw_search_s`` seconds, in which ULS must travel ``min_travel`` metres (else the
    # start waits); the yaw whose ranges fit best (least robust NIS) starts the filter.
    yaw_hypotheses: int = 12
    yaw_search_s: float = 8.0
    min_travel: float = 1.0  # m


@dataclass
class UpdateStats:
    used: int = 0  # ranges fused
    rejected: int = 0  # ranges the gate rejected
    nis: float = 0.0  # sum of the normalized innovations squared of the fused ranges
    ok: bool = True  # False: innovation covariance not positive definite / non-finite


# ----------------------------------------------------------------------------- the filter
class ErrorStateKF:
    """The filter proper: nominal state, 15 x 15 error covariance, propagation and updates.

    Args:
        imu: IMU noise densities.
        gravity: m/s^2 (W's z axis points up: ``g = (0, 0, -gravity)``).
        gate_prob: chi-square (1 dof) probability of the per-range gate; ``None`` or >= 1: off.
        huber: Huber threshold on the normalized innovation (``None``: plain Gaussian update).
        update: ``batch`` or ``sequential`` (module docstring).
    """

    def __init__(
        self,
        imu: ImuNoise,
        gravity: float = GRAVITY,
        gate_prob: float | None = 0.997,
        huber: float | None = None,
        update: str = "batch",
    ):
        if update not in UPDATES:
            raise ValueError(f"eskf: update {update!r} not in {UPDATES}")
        if huber is not None and huber <= 0:
            raise ValueError(f"eskf: huber threshold must be positive, got {huber}")
        self.imu = imu
        self.g = np.array([0.0, 0.0, -float(gravity)])
        self.gate = math.inf if gate_prob is None or gate_prob >= 1 else chi2.ppf(gate_prob, 1)
        self.huber = huber
        self.sequential = update == "sequential"
        self.qc = imu.qc()
        self._Qc = np.diag(self.qc)
        self._A = np.zeros((15, 15))  # continuous error dynamics (filled per interval)
        self._A[P_, V_] = np.eye(3)
        self._I15 = np.eye(15)
        self._I6 = np.eye(N_OBS)
        self.reset(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), np.eye(15))

    # --------------------------------------------------------------------------- state
    def reset(self, p, v, R, ba, bg, P) -> None:
        self.p = np.array(p, dtype=np.float64)
        self.v = np.array(v, dtype=np.float64)
        self.R = np.array(R, dtype=np.float64)
        self.ba = np.array(ba, dtype=np.float64)
        self.bg = np.array(bg, dtype=np.float64)
        self.P = np.array(P, dtype=np.float64, order="C")

    def finite(self) -> bool:
        s = self.p.sum() + self.v.sum() + self.R.sum() + self.ba.sum() + self.bg.sum()
        return math.isfinite(s) and math.isfinite(self.P.trace()) and self.P.diagonal().min() > 0

    def pose(self) -> np.ndarray:
        return np.concatenate([self.p, Rotation.from_matrix(self.R).as_quat()])

    # ----------------------------------------------------------------------- propagation
    def propagate(
        self, f: np.ndarray, w: np.ndarray, dt: np.ndarray, rem: np.ndarray | None = None
    ) -> None:
        """Integrate IMU segments: specific force and rate [N, 3] held over ``dt`` [N] seconds.

        ``rem`` [N] (optional, precomputed by `prepare`): time from each segment's midpoint to
        the end of the interval.
        """
        if len(dt) == 0:
            return
        T = float(dt.sum())
        if T <= 0.0:
            return
        if rem is None:
            rem = T - (np.cumsum(dt) - 0.5 * dt)
        dtc = dt[:, None]
        th = (w - self.bg) * dtc  # body rotation increments
        # Rotation vectors of the body relative to the interval start: the cumulative sum with
        # its second-order (coning, BCH) correction, at segment midpoints and at the end.
        cum = np.cumsum(th, axis=0)
        mid = cum - 0.5 * th
        cone = np.cumsum(_cross_rows(mid, th), axis=0)  # sum of phi_before x th (= mid x th)
        phi = cum[-1] + 0.5 * cone[-1]
        mid[1:] += 0.5 * cone[:-1]
        dv_b = _rotate_rows(mid, (f - self.ba) * dtc)  # specific-force dv, start body frame
        dv = dv_b.sum(axis=0)
        R0 = self.R
        self.p += self.v * T + (0.5 * T * T) * self.g + R0 @ (rem @ dv_b)
        dv = R0 @ dv  # in W
        self.v += dv + T * self.g
        R0 = self.R
        self.R = R0 @ rotvec_to_matrix(phi)
        # Covariance: the exact transition exp(A T) (A is nilpotent, A^4 = 0) of the error
        # dynamics with the interval's mean specific force a and attitude Rb:
        # d(dv)/dt = -[a]x dth - Rb dba, d(dth)/dt = -Rb dbg, d(dp)/dt = dv.
        a0, a1, a2 = (dv / T).tolist()
        Rb = 0.5 * (R0 + self.R)
        A = self._A
        A[6, 4], A[6, 5], A[7, 3], A[7, 5], A[8, 3], A[8, 4] = a2, -a1, -a2, a0, a1, -a0
        np.negative(Rb, out=A[V_, BA])
        np.negative(Rb, out=A[TH, BG])
        A2 = A @ A
        F = self._I15 + T * A + (0.5 * T * T) * A2 + (T * T * T / 6.0) * (A2 @ A)
        # Trapezoidal process noise: P <- F (P + Qc T/2) F^T + Qc T/2.
        halfq = (0.5 * T) * self._Qc
        self.P = F @ (self.P + halfq) @ F.T + halfq

    # --------------------------------------------------------------------------- updates
    def range_rows(
        self, z: np.ndarray, anchors: np.ndarray, levers: np.ndarray, noise: RangeNoise
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Jacobians [m, 6] (w.r.t. dp, dtheta), innovations [m] and variances [m] of ranges.

        Args:
            z: [m] measured ranges; anchors: [m, 3] their anchors in W; levers: [m, 3] their
                tags' lever arms in B.
        """
        c = levers @ self.R.T  # tag offsets in W
        diff = c + (self.p - anchors)
        d = np.sqrt((diff * diff).sum(axis=1))
        u = diff / d[:, None]
        H = np.empty((len(z), N_OBS))
        H[:, :3] = u
        H[:, 3:] = _cross_rows(c, u)  # d|p + Exp(dth) c - a| / d dth = (c x u)^T
        r = noise.sigma**2 + (noise.sigma_per_m * d) ** 2
        return H, z - noise.bias - d, r

    def update(
        self, H: np.ndarray, e: np.ndarray, r: np.ndarray, gated: np.ndarray | None = None
    ) -> UpdateStats:
        """Fuse scalar measurements with Jacobians ``H`` [m, 6] on (dp, dtheta).

        Args:
            e: [m] innovations (measured minus predicted), r: [m] noise variances.
            gated: [m] bool, which rows the gate and Huber weight apply to (default: all).
        """
        if len(e) == 0:
            return UpdateStats()
        if self.sequential:
            return self._update_sequential(H, e, r, gated)
        Paa = self.P[:N_OBS, :N_OBS]
        s = ((H @ Paa) * H).sum(axis=1) + r  # innovation variances at the prior
        if s.min() <= 0.0 or not math.isfinite(s.sum()):
            return UpdateStats(ok=False)
        nis = e * e / s
        acc = nis <= self.gate
        if gated is not None:
            acc |= ~gated
        n_acc = int(acc.sum())
        if n_acc == 0:
            return UpdateStats(rejected=len(e))
        if n_acc < len(e):
            H, e, r, nis, s = H[acc], e[acc], r[acc], nis[acc], s[acc]
            gated = None if gated is None else gated[acc]
        if self.huber is not None:
            x = np.sqrt(nis) / self.huber
            if gated is not None:
                x[~gated] = 0.0
            r = r * np.maximum(x, 1.0)
        try:
            ok = self._fuse(H, e, r)
        except np.linalg.LinAlgError:
            ok = False
        return UpdateStats(n_acc, len(acc) - n_acc, float(nis.sum()), ok)

    def _fuse(self, H, e, r) -> bool:
        """Information-form update on the observed block, exact for the whole state."""
        P = self.P
        Pa = P[:, :N_OBS].copy()  # [15, 6]
        Paa = Pa[:N_OBS]
        HW = H * (1.0 / r)[:, None]
        Y = HW.T @ H  # 6 x 6 information of the ranges
        y = HW.T @ e
        Paa_post = np.linalg.solve(self._I6 + Paa @ Y, Paa)  # (Paa^-1 + Y)^-1
        if not math.isfinite(Paa_post.trace()):
            return False
        Yp = Y @ Paa_post
        Z = Y - Yp @ Y  # H^T S^-1 H
        zv = y - Yp @ y  # H^T S^-1 e
        dx = Pa @ zv
        P -= Pa @ Z @ Pa.T
        P[:N_OBS, :N_OBS] = Paa_post
        self.P = 0.5 * (P + P.T)
        self._inject(dx)
        return True

    def _update_sequential(self, H, e, r, gated) -> UpdateStats:
        P = self.P
        dx = np.zeros(15)
        st = UpdateStats()
        for i in range(len(e)):
            h = H[i]
            u = P[:, :N_OBS] @ h
            s = float(u[:N_OBS] @ h) + r[i]
            if not s > 0.0:
                return UpdateStats(ok=False)
            nu = float(e[i] - h @ dx[:N_OBS])
            q = nu * nu / s
            g = gated is None or gated[i]
            if g and q > self.gate:
                st.rejected += 1
                continue
            if g and self.huber is not None and q > self.huber**2:
                s += r[i] * (math.sqrt(q) / self.huber - 1.0)
            k = u / s
            dx += k * nu
            P -= np.outer(k, u)
            st.used += 1
            st.nis += q
        self.P = 0.5 * (P + P.T)
        self._inject(dx)
        return st

    def _inject(self, dx: np.ndarray) -> None:
        self.p += dx[P_]
        self.R = rotvec_to_matrix(dx[TH]) @ self.R
        self.v += dx[V_]
        self.ba += dx[BA]
        self.bg += dx[BG]

    def orthonormalize(self) -> None:
        U, _, Vt = np.linalg.svd(self.R)
        self.R = U @ Vt


# ----------------------------------------------------------------------------- sequences
@dataclass
class Prepared:
    """Per-sequence arrays the filter loop slices (IMU segments and ranges by step)."""

    seg_f: np.ndarray  # [S, 3]
    seg_w: np.ndarray  # [S, 3]
    seg_dt: np.ndarray  # [S]
    seg_rem: np.ndarray  # [S] time from the segment's midpoint to the end of its step
    seg_idx: np.ndarray  # [T] segments of step k: seg_idx[k-1]:seg_idx[k]
    z: np.ndarray  # [K] ranges of all steps (step-major)
    anchors: np.ndarray  # [K, 3]
    levers: np.ndarray  # [K, 3]
    meas_idx: np.ndarray  # [T + 1] ranges of step k: meas_idx[k]:meas_idx[k+1]


def imu_segments(seq: Sequence):
    """IMU on the union of the IMU and step times: per segment the mean of its end values.

    Returns (f [S, 3], w [S, 3], dt [S], rem [S], idx [T]) with step ``k``'s segments
    ``idx[k-1]:idx[k]`` and ``rem`` the time from a segment's midpoint to its step.
    Outside the IMU's time span the first / last sample is held.
    """
    if not seq.has_imu or len(seq.imu_t) < 2:
        raise ValueError(
            f"eskf needs IMU data: sequence {seq.name!r} has "
            f"{'no IMU' if not seq.has_imu else f'{len(seq.imu_t)} IMU sample(s)'}"
        )
    t, it = seq.t, seq.imu_t
    inner = it[(it > t[0]) & (it < t[-1])]
    # Drop IMU times within a microsecond of a step time (no slivers of segments).
    j = np.clip(np.searchsorted(t, inner), 1, len(t) - 1)
    near = np.minimum(np.abs(inner - t[j - 1]), np.abs(inner - t[j])) < 1e-6
    b = np.union1d(inner[~near], t)
    vals = np.stack([np.interp(b, it, seq.imu[:, c]) for c in range(6)], axis=1)
    seg = 0.5 * (vals[:-1] + vals[1:])
    idx = np.searchsorted(b, t)
    step = np.searchsorted(idx, np.arange(len(b) - 1), side="right")  # step each segment ends
    rem = t[np.minimum(step, len(t) - 1)] - 0.5 * (b[:-1] + b[1:])
    return seg[:, :3].copy(), seg[:, 3:].copy(), np.diff(b), rem, idx


def prepare(seq: Sequence) -> Prepared:
    f, w, dt, rem, idx = imu_segments(seq)
    k, i, j = np.nonzero(seq.mask)
    return Prepared(
        f,
        w,
        dt,
        rem,
        idx,
        seq.ranges[k, i, j],
        seq.anchors_w[j],
        seq.tags_b[i],
        np.searchsorted(k, np.arange(len(seq.t) + 1)),
    )


def range_residuals(seqs: list[Sequence]) -> tuple[np.ndarray, np.ndarray]:
    """Measured minus true ranges (from ground truth, surveyed anchors) and true distances."""
    res, dist = [], []
    for seq in seqs:
        if not seq.has_gt:
            raise ValueError(
                f"eskf: learned range noise needs ground truth ({seq.name!r} has none)"
            )
        q = tag_positions_w(seq.gt_at_steps(), seq.tags_b)
        d = np.linalg.norm(q[:, :, None] - seq.anchors_w[None, None], axis=-1)
        res.append((seq.ranges - d)[seq.mask])
        dist.append(d[seq.mask])
    return np.concatenate(res), np.concatenate(dist)


def fit_range_noise(
    residuals: np.ndarray, dist: np.ndarray, fit_bias: bool = True, bins: int = 10
) -> RangeNoise:
    """Robust fit of ``sigma(d)^2 = sigma^2 + (sigma_per_m d)^2`` (and a constant bias).

    The bias is the median residual; per distance bin (quantiles) the std is 1.4826 MAD, so
    that outliers (NLOS, multipath), which the gate handles, do not inflate it.
    """
    if len(residuals) < 10 * bins:
        raise ValueError(f"eskf: too few training ranges ({len(residuals)}) to fit the noise")
    bias = float(np.median(residuals)) if fit_bias else 0.0
    r = residuals - bias
    edges = np.quantile(dist, np.linspace(0, 1, bins + 1))
    which = np.clip(np.searchsorted(edges, dist, side="right") - 1, 0, bins - 1)
    d2, s2 = [], []
    for b in range(bins):
        rb = r[which == b]
        if len(rb) < 10:
            continue
        mad = 1.4826 * np.median(np.abs(rb - np.median(rb)))
        d2.append(np.mean(dist[which == b] ** 2))
        s2.append(mad**2)
    d2, s2 = np.array(d2), np.array(s2)
    A = np.stack([np.ones_like(d2), d2], axis=1)
    coef, *_ = np.linalg.lstsq(A, s2, rcond=None)
    if coef[1] < 0:  # no growth with distance: a constant std
        coef = np.array([float(np.mean(s2)), 0.0])
    if coef[0] <= 0:
        coef = np.array([float(np.min(s2)), max(float(coef[1]), 0.0)])
    return RangeNoise(sigma=float(np.sqrt(coef[0])), sigma_per_m=float(np.sqrt(coef[1])), bias=bias)


# ----------------------------------------------------------------------------- the method
class ESKF:
    """The ESKF as an nrio method (``nrio-eval method=eskf``): one pose per UWB step.

    Args:
        name: method name (metric keys ``<name>/<split>/...``).
        imu: `ImuNoise` fields (the simulator's IMU specification by default).
        gravity: m/s^2, used when the sequence's metadata does not give it (``sim.gravity``).
        range_noise: ``config`` (``range_sigma``, ``range_sigma_per_m``, ``range_bias``) or
            ``learned`` (fitted on the training split's residuals in `fit`).
        learn_bias: with ``learned``, also fit a constant range bias (else 0).
        gate_prob, huber, update: see `ErrorStateKF`.
        init: `InitOptions` fields.
        reinit_after: s with every available range rejected after which the filter restarts
            from ULS (lock-out).
        min_ranges_lockout: ranges a step needs for its rejection to count towards a lock-out.
        planar_sigma: m, std of the known-height pseudo-measurement of planar sequences.
        uls: options of the ULS solver used to initialise (``nrio.baselines.uls.ULS``).
        uls_hold_s: asynchronous ranges (steps that hold a few of the pairs in range, a radio
            that ranges one anchor at a time): the ULS start and restarts solve, at each step,
            every pair's latest range at most this old (`nrio.data.steps.assemble_steps`);
            the filter itself fuses each range at its own step.
        pair_bias: ``mean`` / ``median``: remove a constant bias per tag-anchor pair fitted on
            the training split (`nrio.lsq.bias.PairBias`, as ULS-calib) from every range, the
            ULS start included, before the noise is learned or the filter runs;
            ``installation``: also move each anchor where the training split fits it
            (ESKF-inst); None: off.
    """

    def __init__(
        self,
        name: str = "eskf",
        imu: dict | None = None,
        gravity: float = GRAVITY,
        range_noise: str = "config",
        range_sigma: float = 0.1,
        range_sigma_per_m: float = 0.003,
        range_bias: float = 0.1,
        learn_bias: bool = True,
        gate_prob: float | None = 0.99,
        huber: float | None = 1.5,
        update: str = "batch",
        init: dict | None = None,
        reinit_after: float = 2.0,
        min_ranges_lockout: int = 4,
        planar_sigma: float = 0.01,
        uls: dict | None = None,
        uls_hold_s: float = HOLD_S,
        pair_bias: str | None = None,
    ):
        if range_noise not in RANGE_NOISE:
            raise ValueError(f"eskf: range_noise {range_noise!r} not in {RANGE_NOISE}")
        if update not in UPDATES:
            raise ValueError(f"eskf: update {update!r} not in {UPDATES}")
        self.name = name
        self.imu = ImuNoise(**dict(imu or {}))
        self.gravity = float(gravity)
        self.range_noise = range_noise
        self.learn_bias = bool(learn_bias)
        self.noise = RangeNoise(float(range_sigma), float(range_sigma_per_m), float(range_bias))
        self.gate_prob = gate_prob
        self.huber = huber
        self.update = update
        self.init = InitOptions(**dict(init or {}))
        self.reinit_after = float(reinit_after)
        self.min_ranges_lockout = int(min_ranges_lockout)
        self.planar_sigma = float(planar_sigma)
        self.uls = ULS(name="uls", **dict(uls or {"residual": "range"}))
        if not uls_hold_s > 0:
            raise ValueError(f"eskf: uls_hold_s must be > 0, not {uls_hold_s!r}")
        self.uls_hold_s = float(uls_hold_s)
        self.pair_bias = PairBias(pair_bias) if pair_bias else None
        self.fitted = range_noise == "config" and self.pair_bias is None

    @property
    def needs_training(self) -> bool:
        return self.range_noise == "learned" or self.pair_bias is not None

    def fit(self, train: list[Sequence]) -> ESKF:
        if self.pair_bias is not None:
            self.pair_bias.fit(train)
            train = [self.pair_bias.corrected(s) for s in train]
        if self.range_noise == "learned":
            res, dist = range_residuals(train)
            self.noise = fit_range_noise(res, dist, fit_bias=self.learn_bias)
            log.info("eskf: range noise learned on %d ranges: %s", len(res), self.noise)
        self.fitted = True
        return self

    def make_filter(self, seq: Sequence | None = None) -> ErrorStateKF:
        g = self.gravity
        if seq is not None:
            g = float((seq.meta.extra.get("sim") or {}).get("gravity", g))
        return ErrorStateKF(self.imu, g, self.gate_prob, self.huber, self.update)

    # ------------------------------------------------------------------------ estimate
    def estimate(self, seq: Sequence) -> Trajectory:
        if not self.fitted:
            raise RuntimeError(f"{self.name}: call fit() on the training sequences first")
        if self.pair_bias is not None:
            seq = self.pair_bias.corrected(seq)
        prep = prepare(seq)  # raises ValueError without IMU
        uls = self.uls.estimate(held_steps(seq, self.uls_hold_s))
        T = len(seq.t)
        kf = self.make_filter(seq)
        poses = uls.poses.copy()
        valid = uls.valid.copy()
        status = np.full(T, ST_ULS, dtype=np.int8)
        used = np.zeros(T, dtype=np.int32)
        rejected = np.zeros(T, dtype=np.int32)
        nis = np.zeros(T)
        cov = np.zeros((T, N_OBS, N_OBS))
        rots = np.zeros((T, 3, 3))
        k0 = initial_window(seq.t, uls.valid, self.init.window, self.init.min_frames)
        yaw = None
        if k0 is not None and not uls.rot_valid[k0]:  # the tags give no yaw: search for one
            k0, yaw = self._search_yaw(seq, prep, uls, k0)
        if k0 is None:
            log.warning("eskf: %s: never enough ULS solutions to start; ULS throughout", seq.name)
            return Trajectory(seq.t, poses, valid, {"status": status}, rot_valid=uls.rot_valid)
        self._initialise(kf, seq, prep, uls, k0, yaw)
        planar = seq.meta.planar and seq.meta.height is not None
        lost_since = None  # time from which every range has been rejected
        diverged = False
        midx = prep.meas_idx

        def record(k, st):
            poses[k, :3] = kf.p
            rots[k] = kf.R
            cov[k] = kf.P[:N_OBS, :N_OBS]
            status[k] = st

        record(k0, ST_OK)
        valid[k0] = True
        for k in range(k0 + 1, T):
            if not diverged:
                n = midx[k + 1] - midx[k]
                st = ST_OK if n else ST_NO_RANGES
                stats = self._advance(kf, seq, prep, k, planar)
                if stats is not None:
                    used[k], rejected[k], nis[k] = stats.used, stats.rejected, stats.nis
                    diverged = not stats.ok
                    if n >= self.min_ranges_lockout and stats.rejected == n:
                        lost_since = seq.t[k] if lost_since is None else lost_since
                        diverged |= seq.t[k] - lost_since >= self.reinit_after
                    elif stats.used > int(planar):
                        lost_since = None
                diverged = diverged or not kf.finite()
                if not diverged:
                    if k % 256 == 0:
                        kf.orthonormalize()
                    record(k, st)
                    valid[k] = True
                    continue
            # Diverged (now or before): restart from this step's ULS solution if it has one.
            valid[k] = False
            if uls.valid[k]:
                if uls.rot_valid[k]:
                    self._restart(kf, uls, k)
                else:  # the diverged yaw is no start: search again from this step
                    _, yaw = self._search_yaw(seq, prep, uls, k, wait_for_travel=False)
                    self._initialise(kf, seq, prep, uls, k, yaw)
                log.info("eskf: %s: restarted from ULS at t=%.2f s", seq.name, seq.t[k])
                diverged, lost_since = False, None
                record(k, ST_REINIT)
            else:
                status[k] = ST_LOST
                poses[k] = poses[k - 1]
                rots[k] = rots[k - 1]
        on = status != ST_ULS
        poses[on, 3:] = Rotation.from_matrix(rots[on]).as_quat()
        info = {
            "status": status,
            "num_ranges": np.diff(midx).astype(np.int32),
            "num_used": used,
            "num_rejected": rejected,
            "nis": nis,
            "cov_pose": cov,  # [T, 6, 6] covariance of (p, theta in W); 0 where status is ULS
        }
        # the filter integrates the gyroscope: a rotation wherever it runs
        return Trajectory(seq.t, poses, valid, info, rot_valid=on | uls.rot_valid)

    def _advance(self, kf: ErrorStateKF, seq: Sequence, prep: Prepared, k: int, planar: bool):
        """Propagate from step k - 1 to k and fuse step k's ranges (and, planar, the known
        height): the update's `UpdateStats`, or None when there was nothing to fuse."""
        s0, s1 = prep.seg_idx[k - 1], prep.seg_idx[k]
        kf.propagate(prep.seg_f[s0:s1], prep.seg_w[s0:s1], prep.seg_dt[s0:s1], prep.seg_rem[s0:s1])
        m0, m1 = prep.meas_idx[k], prep.meas_idx[k + 1]
        n = m1 - m0
        if not (n or planar):
            return None
        H, e, r = kf.range_rows(prep.z[m0:m1], prep.anchors[m0:m1], prep.levers[m0:m1], self.noise)
        gated = None
        if planar:
            H = np.concatenate([H, np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])])
            e = np.append(e, seq.meta.height - kf.p[2])
            r = np.concatenate([r, [self.planar_sigma**2]])
            gated = np.arange(len(e)) < n
        return kf.update(H, e, r, gated)

    def _search_yaw(self, seq: Sequence, prep: Prepared, uls, k0: int, wait_for_travel=True):
        """(start step, yaw) for a start without a yaw from the tags (`InitOptions`): the first
        start from ``k0`` on whose next ``yaw_search_s`` seconds ULS travels ``min_travel``
        (``wait_for_travel`` False, a restart: ``k0`` itself), and the hypothesis yaw that fits
        those seconds' ranges best; (None, None) if none."""
        o, t = self.init, seq.t
        planar = seq.meta.planar and seq.meta.height is not None
        ok = np.flatnonzero(uls.valid)
        end = int(np.searchsorted(t, t[k0] + o.yaw_search_s, side="right"))
        while k0 is not None and wait_for_travel:
            end = int(np.searchsorted(t, t[k0] + o.yaw_search_s, side="right"))
            span = ok[(ok >= k0) & (ok < end)]
            pos = uls.poses[span, :3]
            if len(span) and np.linalg.norm(pos - pos[0], axis=1).max() >= o.min_travel:
                break
            later = ok[t[ok] > t[k0] + 1.0]  # wait a second and try again
            k0 = None if not len(later) else int(later[0])
        if k0 is None:
            return None, None
        yaws = np.linspace(-np.pi, np.pi, o.yaw_hypotheses, endpoint=False)
        costs = []
        for yaw in yaws:
            kf = self.make_filter(seq)
            self._initialise(kf, seq, prep, uls, k0, yaw)
            cost = 0.0
            for k in range(k0 + 1, end):
                stats = self._advance(kf, seq, prep, k, planar)
                if stats is None:
                    continue
                if not (stats.ok and kf.finite()):
                    cost = np.inf
                    break
                # robust: a rejected range costs as much as a fused one at the gate
                cost += stats.nis + stats.rejected * 10.0
            costs.append(cost)
        best = int(np.argmin(costs))
        log.info(
            "eskf: %s: no yaw from the tags; started at t=%.2f s with yaw %.0f deg, the best "
            "of %d hypotheses over %.0f s",
            seq.name,
            t[k0],
            np.degrees(yaws[best]),
            len(yaws),
            o.yaw_search_s,
        )
        return k0, float(yaws[best])

    # -------------------------------------------------------------------- initialisation
    def _initialise(
        self, kf: ErrorStateKF, seq: Sequence, prep: Prepared, uls, k1: int, yaw=None
    ) -> None:
        """State at step ``k1`` from the window of ULS solutions and IMU samples ending there
        (``yaw``: the start's yaw when the tags give none, `_search_yaw`)."""
        o, t = self.init, seq.t
        win = np.nonzero((t > t[k1] - o.window - 1e-9) & (np.arange(len(t)) <= k1))[0]
        k0 = int(win[0])
        good = win[uls.valid[win]]
        s0, s1 = prep.seg_idx[k0], prep.seg_idx[k1]
        f, w, dt = prep.seg_f[s0:s1], prep.seg_w[s0:s1], prep.seg_dt[s0:s1]
        static = (
            len(dt) >= 2
            and float(f.std(axis=0).max()) < o.static_accel_std
            and float(w.std(axis=0).max()) < o.static_gyro_std
        )
        bg = (w * dt[:, None]).sum(0) / dt.sum() if static else np.zeros(3)
        # Body attitude at each segment boundary relative to the window start (gyro).
        if len(dt):
            phi = np.concatenate([np.zeros((1, 3)), np.cumsum((w - bg) * dt[:, None], axis=0)])
        else:
            phi = np.zeros((1, 3))
        rel = Rotation.from_rotvec(phi)  # B(s) -> B(start)
        rel_end = rel[-1]
        # Mean specific force in the end body frame.
        if len(dt):
            f_start = (rel[:-1].apply(f) * dt[:, None]).sum(0) / dt.sum()
            f_end = rel_end.inv().apply(f_start)
        else:
            f_end = np.array([0.0, 0.0, kf.g[2] * -1.0])
        # Roll / pitch from gravity (low dynamics: the mean acceleration is taken as zero),
        # with the yaw of the mean ULS attitude carried to the window end by the gyro.
        rot_uls = Rotation.from_quat(uls.poses[good, 3:])
        at = rel[np.clip(prep.seg_idx[good] - s0, 0, len(phi) - 1)]
        r_uls = (rot_uls * at.inv() * rel_end).mean()  # B(end) -> W
        up = -kf.g
        R0, _ = Rotation.align_vectors(
            np.stack([up, r_uls.apply([1.0, 0.0, 0.0])]),
            np.stack([f_end, [1.0, 0.0, 0.0]]),
            weights=[np.inf, 1.0],
        )
        # Position (and velocity) from ULS over the window.
        pos = uls.poses[good, :3]
        tt = t[good] - t[k1]
        if static or len(good) < 3:
            p, v = pos.mean(0), np.zeros(3)
            var = pos.var(0)
        else:
            A = np.stack([np.ones_like(tt), tt], axis=1)
            coef, *_ = np.linalg.lstsq(A, pos, rcond=None)
            p, v = coef[0], coef[1]
            var = ((pos - A @ coef) ** 2).mean(0)
        # ULS attitudes are poor away from the anchors (outside their hull they can be off by
        # any angle): refine (p, yaw) on the window's ranges with roll and pitch held, from a
        # grid of yaws.
        frames = win[prep.meas_idx[win + 1] > prep.meas_idx[win]]
        body = Rotation.from_matrix(R0.as_matrix())
        D = rel_end.inv() * rel[np.clip(prep.seg_idx[frames] - s0, 0, len(phi) - 1)]
        if yaw is None:
            p, yaw, sy2 = self._yaw_position(prep, frames, t[frames] - t[k1], D, body, p, v)
        else:  # a hypothesis: half the spacing of the hypotheses
            sy2 = (np.pi / max(o.yaw_hypotheses, 1)) ** 2
        R = Rotation.from_rotvec([0.0, 0.0, yaw]) * body
        sp2 = var + o.pos_sigma_floor**2
        sv = o.vel_sigma_static if static else o.vel_sigma_moving
        st = o.tilt_sigma_static if static else o.tilt_sigma_moving
        sy2 = sy2 + o.yaw_sigma_floor**2
        if static:
            sbg = max(self.imu.gyro_noise_density / math.sqrt(max(dt.sum(), 1e-3)), 1e-4)
        else:
            sbg = self.imu.gyro_bias_init
        P = np.diag(
            np.concatenate(
                [
                    sp2,
                    [st**2, st**2, sy2],
                    np.full(3, sv**2),
                    np.full(3, self.imu.accel_bias_init**2),
                    np.full(3, sbg**2),
                ]
            )
        )
        kf.reset(p, v, R.as_matrix(), np.zeros(3), bg, P)

    def _yaw_position(self, prep, frames, tau, D, body, p0, v, n_yaw: int = 24, iters: int = 6):
        """Least squares of (p, yaw) on the ranges of ``frames`` (times ``tau`` before the end).

        The attitude at the window end is ``Rz(yaw) body``, at frame k ``Rz(yaw) body D_k`` (the
        gyro's rotation ``D_k`` from frame k to the end), the position ``p + v tau_k``. Gauss-
        Newton from ``n_yaw`` yaws and the ULS position; the best start is refined jointly, with
        residuals beyond 5 robust stds dropped. Returns (p, yaw, yaw variance) where the variance
        is that of one frame's ranges (the window's frames share their pair biases).
        """
        noise = self.noise
        sel = np.concatenate([np.arange(prep.meas_idx[k], prep.meas_idx[k + 1]) for k in frames])
        counts = np.diff(prep.meas_idx)[frames]
        which = np.repeat(np.arange(len(frames)), counts)
        z = prep.z[sel] - noise.bias
        anchors = prep.anchors[sel] - np.repeat(tau[:, None] * v, counts, axis=0)
        # Tag offsets before the yaw: body D_k t_i, [n, 3].
        base = body.as_matrix() @ D.as_matrix()  # [F, 3, 3]
        c0 = np.einsum("nij,nj->ni", base[which], prep.levers[sel])
        if len(z) < 4:
            return p0, 0.0, np.pi**2

        def residuals(p, yaw):  # p [Y, 3], yaw [Y] -> r [Y, n], J [Y, n, 4]
            cy, sy = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
            cx = cy * c0[None, :, 0] - sy * c0[None, :, 1]
            cyy = sy * c0[None, :, 0] + cy * c0[None, :, 1]
            q = np.stack([cx, cyy, np.broadcast_to(c0[None, :, 2], cx.shape)], -1)
            diff = q + p[:, None, :] - anchors[None]
            d = np.linalg.norm(diff, axis=-1)
            u = diff / d[..., None]
            J = np.concatenate([u, (u[..., 1] * cx - u[..., 0] * cyy)[..., None]], -1)
            return d - z[None], J

        keep = np.ones(len(z), dtype=bool)
        yaw = np.linspace(-np.pi, np.pi, n_yaw, endpoint=False)
        p = np.repeat(np.asarray(p0, float)[None], n_yaw, axis=0)
        for it in range(2 * iters):
            r, J = residuals(p, yaw)
            if it == iters:  # best start, then outliers out and the joint refinement
                best = int(np.argmin((r**2).sum(1)))
                b = slice(best, best + 1)
                p, yaw, r, J = p[b], yaw[b], r[b], J[b]
                mad = 1.4826 * np.median(np.abs(r[0] - np.median(r[0])))
                keep = np.abs(r[0] - np.median(r[0])) <= 5 * max(mad, noise.sigma)
            Jk, rk = J[:, keep], r[:, keep]
            cols = 3 if it < iters else 4  # the grid holds its yaws, the refinement frees it
            JtJ = np.einsum("yni,ynj->yij", Jk[..., :cols], Jk[..., :cols])
            g = np.einsum("yni,yn->yi", Jk[..., :cols], rk)
            step = -np.linalg.solve(JtJ + 1e-9 * np.eye(cols), g[..., None])[..., 0]
            p = p + step[:, :3]
            if cols == 4:
                yaw = yaw + step[:, 3]
        r, J = residuals(p, yaw)
        Jk = J[0, keep]
        var = noise.sigma**2 + (noise.sigma_per_m * np.abs(z[keep])) ** 2
        info = (Jk / var[:, None]).T @ Jk / len(frames)  # one frame's worth of information
        try:
            var_yaw = float(np.linalg.inv(info)[3, 3])
        except np.linalg.LinAlgError:
            var_yaw = np.pi**2
        return p[0], float(yaw[0]), min(max(var_yaw, 0.0), 0.5**2)

    def _restart(self, kf: ErrorStateKF, uls, k: int) -> None:
        """Restart at step ``k`` from its ULS solution (keeping what is still finite)."""
        o = self.init
        R = kf.R if np.isfinite(kf.R).all() else Rotation.from_quat(uls.poses[k, 3:]).as_matrix()
        U, _, Vt = np.linalg.svd(R)
        v = kf.v if np.isfinite(kf.v).all() and np.linalg.norm(kf.v) < 10 else np.zeros(3)
        ba = kf.ba if np.isfinite(kf.ba).all() else np.zeros(3)
        bg = kf.bg if np.isfinite(kf.bg).all() else np.zeros(3)
        P = np.diag(
            np.concatenate(
                [
                    np.full(3, o.reinit_pos_sigma**2),
                    [o.tilt_sigma_moving**2] * 2 + [o.tilt_sigma_moving**2 + o.yaw_sigma_floor**2],
                    np.full(3, o.reinit_vel_sigma**2),
                    np.full(3, self.imu.accel_bias_init**2),
                    np.full(3, self.imu.gyro_bias_init**2),
                ]
            )
        )
        kf.reset(uls.poses[k, :3], v, U @ Vt, ba, bg, P)


def initial_window(t: np.ndarray, ok: np.ndarray, window: float, min_frames: int) -> int | None:
    """First step ending a ``window``-second span (from the first step) with enough solutions.

    The window slides forward until it holds ``min_frames`` valid ULS frames; None if never.
    """
    c = np.concatenate([[0], np.cumsum(ok)])
    for k in range(int(np.searchsorted(t, t[0] + window - 1e-9)), len(t)):
        k0 = int(np.searchsorted(t, t[k] - window - 1e-9))
        if c[k + 1] - c[k0] >= min_frames and ok[k]:
            return k
    return None


# ----------------------------------------------------------------------------- consistency
# A well-conditioned installation for the consistency check: eight anchors with a height spread
# around a 12 m x 10 m field (z observable everywhere), flights that start 3-4 m outside it.
CONSISTENCY_ANCHORS = [
    [-5.0, -4.0, 0.5],
    [5.0, -4.0, 3.0],
    [5.0, 4.0, 0.5],
    [-5.0, 4.0, 3.0],
    [0.0, -5.0, 2.5],
    [0.0, 5.0, 1.0],
    [-6.0, 0.0, 2.0],
    [6.0, 0.0, 0.8],
]


def gaussian_scene(duration: float = 60.0, count: int = 20, sigma: float = 0.05) -> dict:
    """The outdoor scene on `CONSISTENCY_ANCHORS` with a Gaussian-only channel.

    No pair bias, NLOS, multipath, packet loss or survey error: every range is the true
    distance plus N(0, sigma^2), the IMU is the simulator's (white noise and bias random
    walks), so a consistent filter with these parameters has NEES ~ chi-square.
    """
    from nrio.sim.generate import load_scene_config

    return load_scene_config(
        "outdoor",
        {
            "geometry": {
                "anchors": CONSISTENCY_ANCHORS,
                "anchor_survey_sigma": 0.0,
                "obstacles": [],
            },
            "trajectory": {
                "start_distance": [3.0, 4.0],
                "inside": {"low": [-4.0, -3.0, 1.0], "high": [4.0, 3.0, 2.5]},
            },
            "uwb": {
                "sigma": sigma,
                "sigma_per_m": 0.0,
                "pair_bias_mean": 0.0,
                "pair_bias_std": 0.0,
                "multipath": {"p_los": 0.0, "p_nlos": 0.0},
                "packet_loss": 0.0,
            },
            "splits": {s: {"count": count, "duration": duration} for s in ("train", "val", "test")},
        },
    )


def pose_nees(traj: Trajectory, seq: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """Per-step NEES of position and of attitude (3 dof each) from ``info["cov_pose"]``.

    NaN where the frame is not a filter estimate (ULS frames before the start, restarts).
    """
    from nrio.geometry.poses import interpolate_poses

    gt = interpolate_poses(seq.gt_t, seq.gt, traj.t)
    on = (traj.info["status"] == ST_OK) | (traj.info["status"] == ST_NO_RANGES)
    C = traj.info["cov_pose"][on]
    e_p = traj.poses[on, :3] - gt[on, :3]
    # Attitude error in W: R_true = Exp(e) R_est.
    e_th = (
        Rotation.from_quat(gt[on, 3:]) * Rotation.from_quat(traj.poses[on, 3:]).inv()
    ).as_rotvec()
    out = []
    for e, blk in ((e_p, C[:, :3, :3]), (e_th, C[:, 3:, 3:])):
        x = np.full(len(traj.t), np.nan)
        x[on] = np.einsum("ti,ti->t", e, np.linalg.solve(blk, e[..., None])[..., 0])
        out.append(x)
    return out[0], out[1]
