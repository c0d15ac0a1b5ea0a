"""UWB two-way-ranging channel, vectorized over steps x tags x anchors.

A measured range is

    d = |q - a| + b_pair + sigma(|q - a|) * eps + [blocked] b_nlos + [multipath] m

- ``b_pair``: constant per tag-anchor pair (antenna delays), N(pair_bias_mean, pair_bias_std),
  drawn once per installation (shared by every sequence of a dataset, as on real hardware);
- ``sigma(d) = sqrt(sigma^2 + (sigma_per_m d)^2)``: timing jitter grows with distance because
  the received power falls with it;
- ``b_nlos``: positive excess delay when the straight path crosses a wall or obstacle;
  exponential with a mean per surface kind (summed over the kinds crossed), and correlated in
  time per pair (an AR(1) Gaussian copula with time constant ``nlos_corr_time``) because the
  excess path changes as slowly as the geometry;
- ``m``: with probability ``multipath_p_los`` (``_nlos`` when blocked) per measurement, a
  heavy-tailed Student-t excursion (``scale * |t_dof|`` when ``multipath_positive``: a later
  path is detected, never an earlier one).

A measurement exists when the pair is within ``max_range``, the anchor is available (anchor-loss
schedules below), the packet is not lost (``packet_loss``) and, when blocked, it survives the
surface's ``loss`` probability.

Ranging schedules (``schedule``):
- ``synchronous``: every tag-anchor pair is measured at each step, steps at ``rate`` Hz;
- ``round_robin``: one two-way exchange at a time, the tag-anchor pairs in turn (tag by tag,
  anchor by anchor), ``poll_rate`` exchanges per second in all; exchange k starts at
  ``k / poll_rate`` and completes after a uniform delay in ``[0, poll_jitter)`` (its time stamp),
  and is lost as a whole with probability ``poll_drop`` (on top of the losses above).
  `poll_schedule` gives the exchange times and the pair of each.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter
from scipy.special import log_ndtr

from nrio.sim.scenes import BLOCKER_KINDS, Blockers

MIN_RANGE = 1e-3  # m: the file format requires positive ranges
SCHEDULES = ("synchronous", "round_robin")
TIME_DECIMALS = 6  # round-robin exchange times are stamped to the microsecond


@dataclass
class NlosParams:
    """NLOS channel of one kind of blocking surface.

    Attributes:
        bias_mean: m, mean of the exponential excess delay.
        loss: probability that a blocked measurement is lost (signal below sensitivity).
    """

    bias_mean: float = 0.4
    loss: float = 0.0


@dataclass
class UwbParams:
    """Ranging schedule, rate and channel parameters (see the module docstring; m, s, Hz).

    ``rate`` is the step rate of the ``synchronous`` schedule; ``poll_rate``, ``poll_jitter``
    and ``poll_drop`` are those of ``round_robin``.
    """

    rate: float = 20.0
    sigma: float = 0.05
    sigma_per_m: float = 0.0
    pair_bias_mean: float = 0.1
    pair_bias_std: float = 0.05
    nlos: dict[str, NlosParams] = field(
        default_factory=lambda: {k: NlosParams() for k in BLOCKER_KINDS}
    )
    nlos_corr_time: float = 1.0
    multipath_p_los: float = 0.0
    multipath_p_nlos: float = 0.0
    multipath_scale: float = 0.1
    multipath_dof: float = 2.0
    multipath_positive: bool = True
    packet_loss: float = 0.0
    max_range: float = 100.0
    schedule: str = "synchronous"
    poll_rate: float = 50.0
    poll_jitter: float = 0.0
    poll_drop: float = 0.0

    def __post_init__(self) -> None:
        if self.schedule not in SCHEDULES:
            raise ValueError(f"uwb.schedule: {self.schedule!r} not in {SCHEDULES}")
        if self.schedule == "round_robin":
            if not self.poll_rate > 0:
                raise ValueError(f"uwb.poll_rate must be > 0 Hz, got {self.poll_rate}")
            if not 0.0 <= self.poll_jitter < 1.0 / self.poll_rate:
                raise ValueError(
                    f"uwb.poll_jitter must lie in [0, 1 / poll_rate) = [0, "
                    f"{1.0 / self.poll_rate:g}) s so that exchanges stay in order, "
                    f"got {self.poll_jitter}"
                )
            if not 0.0 <= self.poll_drop < 1.0:
                raise ValueError(f"uwb.poll_drop must lie in [0, 1), got {self.poll_drop}")
        unknown = [k for k in self.nlos if k not in BLOCKER_KINDS]
        if unknown:
            raise ValueError(f"uwb.nlos: unknown surface kind(s) {unknown}; use {BLOCKER_KINDS}")
        self.nlos = {
            k: v if isinstance(v, NlosParams) else NlosParams(**v)
            for k, v in ((k, self.nlos.get(k, NlosParams())) for k in BLOCKER_KINDS)
        }

    @classmethod
    def from_dict(cls, d: dict) -> UwbParams:
        """From a scene's ``uwb`` block (``multipath: {p_los, ...}`` nests those fields)."""
        d = dict(d)
        mp = d.pop("multipath", None)
        if mp is not None:
            d.update({f"multipath_{k}": v for k, v in mp.items()})
        return cls(**d)

    def sigma_at(self, d: np.ndarray) -> np.ndarray:
        """Noise std (m) at true distances ``d`` (m)."""
        return np.sqrt(self.sigma**2 + (self.sigma_per_m * d) ** 2)


def sample_pair_bias(
    params: UwbParams, num_tags: int, num_anchors: int, rng: np.random.Generator
) -> np.ndarray:
    """Constant per-pair biases [M, A] (m) of one installation."""
    return params.pair_bias_mean + params.pair_bias_std * rng.standard_normal(
        (num_tags, num_anchors)
    )


def poll_schedule(
    duration: float,
    num_tags: int,
    num_anchors: int,
    params: UwbParams,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """The exchanges of a ``round_robin`` schedule over ``[0, duration]`` seconds.

    Exchange k starts at ``k / poll_rate`` and is stamped after a uniform delay in
    ``[0, poll_jitter)`` (in whole microseconds), so the stamps increase strictly; it
    measures pair ``k mod (M A)``: tag ``(k // A) mod M``, anchor ``k mod A``. Each anchor is
    thus polled at ``poll_rate / (M A)`` Hz.

    Returns:
        (t [K] exchange times, polled [K, M, A] bool: the one pair each exchange measures)
    """
    k = np.arange(int(np.floor(duration * params.poll_rate + 1e-9)) + 1)
    scale = 10**TIME_DECIMALS  # integer ticks: a delay below one slot never reorders stamps
    start = np.round(k * (scale / params.poll_rate)).astype(np.int64)
    delay = np.floor(rng.random(len(k)) * np.floor(params.poll_jitter * scale)).astype(np.int64)
    t = (start + delay) / scale
    keep = t <= duration
    k, t = k[keep], t[keep]
    pair = k % (num_tags * num_anchors)
    polled = np.zeros((len(k), num_tags, num_anchors), dtype=bool)
    polled[np.arange(len(k)), pair // num_anchors, pair % num_anchors] = True
    return t, polled


@dataclass
class RangeSimulation:
    """Simulated ranges and their error decomposition (all [T, M, A]).

    ``ranges = true + pair_bias + noise + nlos_bias + multipath`` where ``mask``; the components
    are given everywhere in range so that tests can check each distribution on its own.
    """

    ranges: np.ndarray
    mask: np.ndarray
    true: np.ndarray
    in_range: np.ndarray
    nlos: np.ndarray  # line of sight blocked (in range only)
    multipath: np.ndarray  # a multipath excursion was added
    sigma: np.ndarray
    pair_bias: np.ndarray
    noise: np.ndarray
    nlos_bias: np.ndarray
    multipath_error: np.ndarray
    blocked_by: np.ndarray  # [T, M, A, K] bool per surface kind


def simulate_ranges(
    tags_w: np.ndarray,
    anchors_w: np.ndarray,
    params: UwbParams,
    pair_bias: np.ndarray,
    rng: np.random.Generator,
    blockers: Blockers | None = None,
    available: np.ndarray | None = None,
) -> RangeSimulation:
    """Ranges from true tag positions.

    Args:
        tags_w: [T, M, 3] tag positions in W at the step times (uniform at ``params.rate``).
        anchors_w: [A, 3] true anchor positions.
        params: channel parameters.
        pair_bias: [M, A] per-pair bias of the installation.
        rng: random source (every draw below has a fixed shape, so a seed fixes the output).
        blockers: surfaces that block the line of sight (None: open space).
        available: [T, A] bool, anchors switched on (None: all).
    """
    T, M, _ = tags_w.shape
    A = len(anchors_w)
    true = np.linalg.norm(tags_w[:, :, None, :] - anchors_w[None, None], axis=-1)
    in_range = true <= params.max_range
    K = len(BLOCKER_KINDS)
    blocked_by = np.zeros((T, M, A, K), dtype=bool)
    if blockers is not None and len(blockers):
        k, i, j = np.nonzero(in_range)  # only pairs that could be measured are traced
        blocked_by[k, i, j] = blockers.blocked(tags_w[k, i], anchors_w[j])
    nlos = blocked_by.any(-1)
    sigma = params.sigma_at(true)
    noise = sigma * rng.standard_normal((T, M, A))
    kinds = [params.nlos[kind] for kind in BLOCKER_KINDS]
    bias_mean = blocked_by @ np.array([k.bias_mean for k in kinds])  # summed over kinds crossed
    nlos_bias = np.where(nlos, bias_mean * _correlated_exponential(T, M, A, params, rng), 0.0)
    p_mp = np.where(nlos, params.multipath_p_nlos, params.multipath_p_los)
    multipath = rng.random((T, M, A)) < p_mp
    excursion = params.multipath_scale * rng.standard_t(params.multipath_dof, (T, M, A))
    if params.multipath_positive:
        excursion = np.abs(excursion)
    multipath_error = np.where(multipath, excursion, 0.0)
    pb = np.broadcast_to(pair_bias[None], (T, M, A))
    # A packet survives the link and every kind of surface it crosses, independently.
    survive = (1.0 - params.packet_loss) * np.where(
        blocked_by, 1.0 - np.array([k.loss for k in kinds]), 1.0
    ).prod(axis=-1)
    mask = in_range & (rng.random((T, M, A)) < survive)
    if available is not None:
        mask &= np.asarray(available, bool)[:, None, :]
    ranges = np.maximum(true + pb + noise + nlos_bias + multipath_error, MIN_RANGE)
    return RangeSimulation(
        ranges=np.where(mask, ranges, 0.0),
        mask=mask,
        true=true,
        in_range=in_range,
        nlos=nlos & in_range,
        multipath=multipath & in_range,
        sigma=sigma,
        pair_bias=pb,
        noise=noise,
        nlos_bias=nlos_bias,
        multipath_error=multipath_error,
        blocked_by=blocked_by,
    )


def _correlated_exponential(T, M, A, params: UwbParams, rng) -> np.ndarray:
    """Exp(1) marginals per pair, AR(1)-correlated along time through a Gaussian copula."""
    eps = rng.standard_normal((T, M, A))
    tau = params.nlos_corr_time
    if tau > 0 and T > 1:
        rho = float(np.exp(-1.0 / (params.rate * tau)))
        eps[0] /= np.sqrt(1.0 - rho**2)  # start in the stationary distribution
        eps = lfilter([np.sqrt(1.0 - rho**2)], [1.0, -rho], eps, axis=0)
    return -log_ndtr(eps)  # -log U with U = Phi(z) uniform: exponential with mean 1


# ------------------------------------------------------------------------ anchor losses
def random_outages(
    num_steps: int,
    num_anchors: int,
    rate: float,
    fraction: float,
    mean_duration: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Anchors randomly lost: a two-state Markov chain per anchor, off a ``fraction`` of the time.

    Args:
        rate: steps per second.
        fraction: stationary probability that an anchor is off.
        mean_duration: mean length of an outage (s); at or below one step the losses are
            independent per step.

    Returns:
        [T, A] bool, True where the anchor is available.
    """
    if fraction <= 0:
        return np.ones((num_steps, num_anchors), dtype=bool)
    p_on = min(1.0, 1.0 / max(mean_duration * rate, 1.0))  # off -> on per step
    p_off = min(1.0, p_on * fraction / (1.0 - fraction))  # on -> off, for the stationary fraction
    u = rng.random((num_steps, num_anchors))
    off = np.empty((num_steps, num_anchors), dtype=bool)
    off[0] = rng.random(num_anchors) < fraction
    for k in range(1, num_steps):  # a Markov chain is sequential; vectorized over anchors
        off[k] = np.where(off[k - 1], u[k] >= p_on, u[k] < p_off)
    return ~off


@dataclass
class OutageWindows:
    """Scripted anchor-loss windows (test sequences).

    Attributes:
        available: [T, A] bool.
        missing: [T] bool, inside a window.
        few: [T] bool, inside a window's sub-window with only ``keep`` anchors.
    """

    available: np.ndarray
    missing: np.ndarray
    few: np.ndarray


def outage_windows(
    t: np.ndarray,
    dist_body: np.ndarray,
    max_range: float,
    count: int,
    duration: float,
    fraction: float,
    margin: float,
    few_duration: float,
    few_keep: list[int],
    rng: np.random.Generator,
) -> OutageWindows:
    """Windows where a ``fraction`` of all anchors is missing, each with a few-anchor moment.

    Windows of ``duration`` seconds are placed at random without overlap, at least ``margin``
    seconds from the ends. In window w a random ``fraction`` of the anchors is off; in its middle,
    for ``few_duration`` seconds, only the ``few_keep[w % len(few_keep)]`` anchors nearest to the
    body (among those in range) stay on.

    Args:
        t: [T] step times.
        dist_body: [T, A] distance from the body to each anchor.
    """
    T, A = dist_body.shape
    available = np.ones((T, A), dtype=bool)
    missing = np.zeros(T, dtype=bool)
    few = np.zeros(T, dtype=bool)
    span = (t[-1] - t[0]) - 2 * margin - count * duration
    if count <= 0:
        return OutageWindows(available, missing, few)
    if span < 0:
        raise ValueError(
            f"{count} windows of {duration} s with {margin} s margins do not fit in "
            f"a {t[-1] - t[0]:.1f} s sequence"
        )
    # Non-overlapping starts: sorted uniform gaps over the free time.
    gaps = np.sort(rng.uniform(0.0, span, count))
    starts = t[0] + margin + gaps + np.arange(count) * duration
    for w, t0 in enumerate(starts):
        win = (t >= t0) & (t < t0 + duration)
        off = rng.permutation(A)[: int(round(fraction * A))]
        available[np.ix_(win, off)] = False
        missing |= win
        f0 = t0 + 0.5 * (duration - few_duration)
        sub = (t >= f0) & (t < f0 + few_duration)
        if sub.any():
            k0 = int(np.argmax(sub))
            d = np.where(dist_body[k0] <= max_range, dist_body[k0], np.inf)
            keep = np.argsort(d)[: few_keep[w % len(few_keep)]]
            on = np.zeros(A, dtype=bool)
            on[keep] = True
            available[sub] = on
            few |= sub
    return OutageWindows(available, missing, few)
