"""Range calibrations fitted against ground truth (ULS-calib, ``range_bias`` of nrio-train):
a constant bias per tag-anchor pair, and optionally each anchor's position (``installation``)."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from nrio.data.sequence import Sequence
from nrio.geometry.poses import tag_positions_w


def range_errors(seq: Sequence) -> np.ndarray:
    """Measured minus true range [T, M, A] (NaN where not measured)."""
    q = tag_positions_w(seq.gt_at_steps(), seq.tags_b)  # [T,M,3]
    true = np.linalg.norm(q[:, :, None, :] - seq.anchors_w[None, None], axis=-1)
    return np.where(seq.mask, seq.ranges - true, np.nan)


ESTIMATORS = ("median", "mean", "installation")


class PairBias:
    """A constant bias per (tag_id, anchor_id) fitted on training sequences with ground truth.

    ``median`` / ``mean``: the median (mean) of each pair's errors against the surveyed anchor
    positions. ``installation``: each anchor's position offset from its survey (3 numbers per
    anchor id) and the pair biases, fitted jointly by Huber-weighted Gauss-Newton least squares
    (`fit_installation`): a survey error changes a range by the offset's projection on the
    anchor-to-tag direction, which a constant per pair can only average over the directions the
    training flights came from (docs/training.md, "Ranges corrected per tag-anchor pair").
    `corrected` moves the anchors and corrects the ranges.
    """

    def __init__(self, estimator: str = "median", huber: float = 0.2, offset_prior: float = 0.1):
        if estimator not in ESTIMATORS:
            raise ValueError(f"unknown bias estimator {estimator!r}; choose one of {ESTIMATORS}")
        self.estimator = estimator
        self.huber, self.offset_prior = float(huber), float(offset_prior)
        self.bias: dict[tuple[str, str], float] = {}
        self.anchor_offset: dict[str, np.ndarray] = {}  # installation: true - surveyed, in W

    def fit(self, sequences: list[Sequence]) -> PairBias:
        for seq in sequences:
            if not seq.has_gt:
                raise ValueError(f"sequence {seq.name!r} has no ground truth to fit biases on")
        if self.estimator == "installation":
            self.bias, self.anchor_offset = fit_installation(
                sequences, huber=self.huber, offset_prior=self.offset_prior
            )
            if not self.bias:
                raise ValueError("no valid ranges in the training sequences to fit biases on")
            return self
        errors: dict[tuple[str, str], list[np.ndarray]] = {}
        for seq in sequences:
            err = range_errors(seq)
            for i, tag in enumerate(seq.tag_ids):
                for j, anchor in enumerate(seq.anchor_ids):
                    e = err[:, i, j]
                    errors.setdefault((tag, anchor), []).append(e[np.isfinite(e)])
        reduce = np.median if self.estimator == "median" else np.mean
        self.bias = {
            k: float(reduce(np.concatenate(v))) for k, v in errors.items() if sum(map(len, v))
        }
        if not self.bias:
            raise ValueError("no valid ranges in the training sequences to fit biases on")
        return self

    def table(self, seq: Sequence) -> np.ndarray:
        """Bias [M, A] for the tags and anchors of ``seq`` (0 for pairs never seen in fit)."""
        return self.table_for(seq.tag_ids, seq.anchor_ids, seq.mask.any(axis=0), seq.name)

    def table_for(self, tag_ids, anchor_ids, used=None, where: str = "") -> np.ndarray:
        """Bias [M, A] for these tag and anchor ids (0 for pairs never seen in fit, with a
        warning for those that ``used`` [M, A] marks as measured; default: all)."""
        out = np.zeros((len(tag_ids), len(anchor_ids)))
        unseen = []
        for i, tag in enumerate(tag_ids):
            for j, anchor in enumerate(anchor_ids):
                if (tag, anchor) in self.bias:
                    out[i, j] = self.bias[(tag, anchor)]
                elif used is None or used[i, j]:
                    unseen.append((tag, anchor))
        if unseen:
            warnings.warn(
                f"{f'sequence {where!r}: ' if where else ''}no fitted bias for {len(unseen)} "
                f"tag-anchor pair(s) (e.g. {unseen[0]}); using 0 for them",
                stacklevel=2,
            )
        return out

    def anchor_offsets_for(self, anchor_ids) -> np.ndarray:
        """[A, 3] offsets (m, W) to add to the surveyed anchors (0 for ids never fitted)."""
        zero = np.zeros(3)
        return np.array([self.anchor_offset.get(str(a), zero) for a in anchor_ids]).reshape(-1, 3)

    def correct(self, seq: Sequence) -> np.ndarray:
        """Ranges [T, M, A] with the bias removed (still 0 where not measured)."""
        return np.where(seq.mask, seq.ranges - self.table(seq)[None], 0.0)

    def corrected(self, seq: Sequence) -> Sequence:
        """A copy of ``seq`` whose ranges have the bias removed and whose anchors are moved by
        the fitted offsets (``installation``)."""
        anchors = seq.anchors_w + self.anchor_offsets_for(seq.anchor_ids)
        return dataclasses.replace(seq, ranges=self.correct(seq), anchors_w=anchors)

    def to_records(self) -> list[list] | dict[str, list[list]]:
        """Plain data for a checkpoint: ``[[tag_id, anchor_id, bias], ...]``, or with anchor
        offsets ``{"pairs": [...], "anchors": [[anchor_id, dx, dy, dz], ...]}``."""
        pairs = [[t, a, b] for (t, a), b in sorted(self.bias.items())]
        if not self.anchor_offset:
            return pairs
        anchors = [[a, *map(float, d)] for a, d in sorted(self.anchor_offset.items())]
        return {"pairs": pairs, "anchors": anchors}

    @classmethod
    def from_records(cls, records, estimator: str = "mean") -> PairBias | None:
        """The inverse of `to_records` (None for None: no correction)."""
        if records is None:
            return None
        anchors = []
        if hasattr(records, "keys"):  # a dict, or the DictConfig of a checkpoint's config
            records, anchors = records.get("pairs"), records.get("anchors") or []
            estimator = "installation"
        out = cls(estimator)
        try:
            out.bias = {(str(t), str(a)): float(b) for t, a, b in records}
        except (TypeError, ValueError) as e:
            raise ValueError(f"range_bias: expected [[tag_id, anchor_id, bias], ...]: {e}") from e
        try:
            out.anchor_offset = {str(a): np.array([dx, dy, dz], float) for a, dx, dy, dz in anchors}
        except (TypeError, ValueError) as e:
            raise ValueError(
                f"range_bias anchors: expected [[anchor_id, dx, dy, dz], ...]: {e}"
            ) from e
        return out


def fit_installation(
    sequences: list[Sequence], huber: float = 0.2, offset_prior: float = 0.1, iters: int = 5
) -> tuple[dict[tuple[str, str], float], dict[str, np.ndarray]]:
    """Each anchor's offset from its survey and each tag-anchor pair's bias, from ranges
    against ground truth: ``range = |q - (a + d_a)| + b_pair + noise``, solved by Gauss-Newton
    with Huber weights (residuals beyond ``huber`` m count linearly: NLOS and multipath are
    positive and heavy-tailed) and a zero-mean Gaussian prior of std ``offset_prior`` m on
    each offset component (an anchor seen from one direction only keeps its survey along it,
    its pairs' biases taking the rest). Returns (pair biases, anchor offsets)."""
    anchors = sorted({a for s in sequences for a in s.anchor_ids})
    pairs = sorted({(t, a) for s in sequences for t in s.tag_ids for a in s.anchor_ids})
    a_idx = {a: i for i, a in enumerate(anchors)}
    p_idx = {p: i for i, p in enumerate(pairs)}
    # per sequence, per measured range: anchor index, pair index, tag position [3], range,
    # surveyed anchor [3]
    rows = []
    for seq in sequences:
        q = tag_positions_w(seq.gt_at_steps(), seq.tags_b)  # [T,M,3]
        k, i, j = np.nonzero(seq.mask)
        ai = np.array([a_idx[seq.anchor_ids[jj]] for jj in range(seq.num_anchors)])[j]
        pi = np.array([[p_idx[(t, a)] for a in seq.anchor_ids] for t in seq.tag_ids])[i, j]
        rows.append((ai, pi, q[k, i], seq.ranges[k, i, j], seq.anchors_w[j]))
    ai, pi, q, r, a0 = (np.concatenate(c) for c in zip(*rows, strict=True))
    if not len(r):
        return {}, {}
    nA, nP = len(anchors), len(pairs)
    d = np.zeros((nA, 3))
    b = np.zeros(nP)
    counts = np.bincount(pi, minlength=nP)
    for _ in range(iters):
        diff = q - (a0 + d[ai])
        rho = np.linalg.norm(diff, axis=-1)
        u = diff / np.maximum(rho, 1e-9)[:, None]  # d rho / d offset = -u
        e = r - rho - b[pi]
        w = np.where(np.abs(e) <= huber, 1.0, huber / np.maximum(np.abs(e), 1e-12))
        # normal equations of [offsets (3 nA), biases (nP)]; row: -u . dd + db = e
        n = 3 * nA + nP
        H = np.zeros((n, n))
        g = np.zeros(n)
        J_d = -u  # [N,3]
        for c1 in range(3):
            for c2 in range(3):
                np.add.at(H, (3 * ai + c1, 3 * ai + c2), w * J_d[:, c1] * J_d[:, c2])
            np.add.at(H, (3 * ai + c1, 3 * nA + pi), w * J_d[:, c1])
            np.add.at(H, (3 * nA + pi, 3 * ai + c1), w * J_d[:, c1])
            np.add.at(g, 3 * ai + c1, w * J_d[:, c1] * e)
        np.add.at(H, (3 * nA + pi, 3 * nA + pi), w)
        np.add.at(g, 3 * nA + pi, w * e)
        # the prior on the offsets, in units of the weighted residuals' variance
        sigma2 = np.sum(w * e**2) / max(np.sum(w), 1.0)
        ridge = sigma2 / offset_prior**2
        idx = np.arange(3 * nA)
        H[idx, idx] += ridge
        g[: 3 * nA] -= ridge * d.ravel()
        unseen = 3 * nA + np.flatnonzero(counts == 0)
        H[unseen, unseen] = 1.0
        step = np.linalg.solve(H, g)
        d = d + step[: 3 * nA].reshape(nA, 3)
        b = b + step[3 * nA :]
    bias = {p: float(b[k]) for p, k in p_idx.items() if counts[k]}
    seen = np.bincount(ai, minlength=nA)
    offset = {a: d[k].copy() for a, k in a_idx.items() if seen[k]}
    return bias, offset
