"""Per tag-anchor pair range-bias models fitted against ground truth (ULS-calib)."""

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


class PairBias:
    """A constant bias per (tag_id, anchor_id), the median (or mean) of the training errors."""

    def __init__(self, estimator: str = "median"):
        if estimator not in ("median", "mean"):
            raise ValueError(f"unknown bias estimator {estimator!r}; choose 'median' or 'mean'")
        self.estimator = estimator
        self.bias: dict[tuple[str, str], float] = {}

    def fit(self, sequences: list[Sequence]) -> PairBias:
        errors: dict[tuple[str, str], list[np.ndarray]] = {}
        for seq in sequences:
            if not seq.has_gt:
                raise ValueError(f"sequence {seq.name!r} has no ground truth to fit biases on")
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

    def correct(self, seq: Sequence) -> np.ndarray:
        """Ranges [T, M, A] with the bias removed (still 0 where not measured)."""
        return np.where(seq.mask, seq.ranges - self.table(seq)[None], 0.0)

    def corrected(self, seq: Sequence) -> Sequence:
        """A copy of ``seq`` whose ranges have the bias removed."""
        return dataclasses.replace(seq, ranges=self.correct(seq))

    def to_records(self) -> list[list]:
        """``[[tag_id, anchor_id, bias], ...]``: plain data for a checkpoint."""
        return [[t, a, b] for (t, a), b in sorted(self.bias.items())]

    @classmethod
    def from_records(cls, records, estimator: str = "mean") -> PairBias | None:
        """The inverse of `to_records` (None for None: no correction)."""
        if records is None:
            return None
        out = cls(estimator)
        try:
            out.bias = {(str(t), str(a)): float(b) for t, a, b in records}
        except (TypeError, ValueError) as e:
            raise ValueError(f"range_bias: expected [[tag_id, anchor_id, bias], ...]: {e}") from e
        return out
