"""Step assembly: synchronous steps from ranges that arrive one at a time.

Many UWB radios range one anchor at a time (two-way ranging polled round-robin), so every
range has its own timestamp. Read as they are, such ranges make a `Sequence` whose steps hold
one range each: least squares cannot solve a step from one range, and the graph models see one
anchor at a time. `resample` assembles steps at a fixed rate instead: the step at time ``t``
holds, for every tag-anchor pair, the **latest range of that pair measured at or before t**,
if it is at most ``max_age_s`` old (a causal hold).

Why a causal hold and not an interpolation between a pair's two neighbouring ranges: the
`Localizer` runs online and can only use ranges that have arrived (an interpolation would have
to wait for the next range of every pair, one polling cycle of latency), and the offline passes
must see exactly what the online one sees. The price is that a held range is up to
``max_age_s`` old: at speed v it is off by at most v * max_age_s. Keep ``max_age_s`` a little
above one polling cycle (the interval between two ranges of one pair), so that every pair in
range is found at every step, and no longer.

`RangeHold` is the streaming form (one range in at a time, one step out on request); `resample`
and `assemble_steps` are its vectorised form over a whole sequence, and give the same steps
(tested). The IMU and ground truth are left as they are.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from nrio.data.sequence import Sequence

ASYNC_WINDOW_S = 1.0  # s: the window in which the pairs in range around a step are counted
ASYNC_FILL = 0.5  # a sequence whose median step holds fewer than this share of them is async


def check_options(hz, max_age_s) -> None:
    """Raise ValueError naming the data option for a rate or maximum age that is not > 0."""
    if isinstance(hz, bool) or not isinstance(hz, (int, float)) or not hz > 0:
        raise ValueError(f"data.resample_hz must be a number > 0 (or null), not {hz!r}")
    if isinstance(max_age_s, bool) or not isinstance(max_age_s, (int, float)) or not max_age_s > 0:
        raise ValueError(f"data.resample_max_age_s must be a number > 0, not {max_age_s!r}")


def step_times(t_first: float, t_last: float, hz: float) -> np.ndarray:
    """Step times on the grid of multiples of 1/hz that lie within [t_first, t_last]."""
    k0, k1 = math.ceil(t_first * hz - 1e-9), math.floor(t_last * hz + 1e-9)
    return np.arange(k0, k1 + 1, dtype=np.float64) / hz


def assemble_steps(seq: Sequence, t: np.ndarray, max_age_s: float) -> Sequence:
    """The sequence with steps at the times ``t``: each pair's latest range at or before a
    step, if at most ``max_age_s`` older (see the module docstring)."""
    t = np.asarray(t, dtype=np.float64)
    T, M, A = len(t), seq.num_tags, seq.num_anchors
    ranges = np.zeros((T, M, A))
    mask = np.zeros((T, M, A), dtype=bool)
    for i in range(M):
        for j in range(A):
            sel = seq.mask[:, i, j]
            if not sel.any():
                continue
            t_pair, r_pair = seq.t[sel], seq.ranges[sel, i, j]
            k = np.searchsorted(t_pair, t, side="right") - 1  # latest at or before each step
            ok = k >= 0
            ok[ok] = t[ok] - t_pair[k[ok]] <= max_age_s + 1e-9
            ranges[ok, i, j] = r_pair[k[ok]]
            mask[ok, i, j] = True
    return dataclasses.replace(seq, t=t, ranges=ranges, mask=mask)


def resample(seq: Sequence, hz: float, max_age_s: float) -> Sequence:
    """`assemble_steps` at ``hz`` steps per second over the span of the sequence's ranges."""
    check_options(hz, max_age_s)
    return assemble_steps(seq, step_times(seq.t[0], seq.t[-1], float(hz)), float(max_age_s))


def step_fill(t: np.ndarray, mask: np.ndarray, window_s: float = ASYNC_WINDOW_S) -> float:
    """The median over steps of the share of the tag-anchor pairs measured within the step's
    window (``window_s`` seconds, windows aligned to the first step) that the step holds: 1 for
    synchronous steps, about 1 / (number of anchors) for a radio that ranges one at a time."""
    T = len(t)
    if T == 0:
        return 1.0
    flat = mask.reshape(T, -1)
    w = np.floor((t - t[0]) / window_s).astype(np.int64)
    _, inverse = np.unique(w, return_inverse=True)
    seen = np.zeros((inverse.max() + 1, flat.shape[1]), dtype=bool)
    np.logical_or.at(seen, inverse, flat)
    in_range = seen.sum(1)[inverse]
    share = flat.sum(1) / np.maximum(in_range, 1)
    return float(np.median(share))


class RangeHold:
    """The streaming step assembly of `assemble_steps`: ``add`` ranges as they arrive, ``step``
    returns the held ranges [M, A] and mask at a step time."""

    def __init__(self, num_tags: int, num_anchors: int, max_age_s: float):
        if not max_age_s > 0:
            raise ValueError(f"max_age_s must be > 0, not {max_age_s!r}")
        self.max_age_s = float(max_age_s)
        self.t = np.full((num_tags, num_anchors), -np.inf)
        self.r = np.zeros((num_tags, num_anchors))

    def add(self, t: float, ranges: np.ndarray, mask: np.ndarray) -> None:
        """Ranges [M, A] measured at time ``t`` where ``mask`` is True."""
        mask = np.asarray(mask, dtype=bool)
        self.t[mask] = t
        self.r[mask] = np.asarray(ranges, dtype=np.float64)[mask]

    def step(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The ranges [M, A] and mask of a step at ``t`` (ranges added at or before ``t``)."""
        mask = (self.t <= t) & (t - self.t <= self.max_age_s + 1e-9)
        return np.where(mask, self.r, 0.0), mask
