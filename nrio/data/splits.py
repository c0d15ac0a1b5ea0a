"""Dataset splits from a data config (``root`` plus ``train``/``val``/``test`` lists).

The train and val splits (fitted on, and choosing a checkpoint) keep only the steps their
ground truth covers; test keeps every step, and the evaluation scores those it covers.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

from nrio.data.folder import read_split
from nrio.data.sequence import Sequence

log = logging.getLogger("nrio.data")

SPLITS = ("train", "val", "test")
FITTED_SPLITS = ("train", "val")
DEFAULT_MAX_AGE_S = 0.25  # s, data.resample_max_age_s (conf/data/folder.yaml)


def load_splits(data_cfg: Mapping, splits: tuple[str, ...] = SPLITS) -> dict[str, list[Sequence]]:
    """Read the sequences of each requested split of a ``data=`` config group entry."""
    missing = [k for k in ("root", *splits) if k not in data_cfg]
    if missing:
        raise KeyError(f"data config lacks key(s) {missing} (has {sorted(data_cfg)})")
    kw = dict(
        cache=bool(data_cfg.get("cache", True)),
        resample_hz=data_cfg.get("resample_hz"),
        resample_max_age_s=data_cfg.get("resample_max_age_s", DEFAULT_MAX_AGE_S),
    )
    out = {s: read_split(data_cfg["root"], list(data_cfg[s] or []), **kw) for s in splits}
    for s in FITTED_SPLITS:
        if s in out:
            out[s] = [_within_gt(q, s) for q in out[s]]
    return out


def _within_gt(seq: Sequence, split: str) -> Sequence:
    """The part of a train / val sequence its ground truth covers (no ground truth: as is, for
    the caller to refuse)."""
    if not seq.has_gt:
        return seq
    try:
        inner = seq.within_gt()
    except ValueError as e:
        raise ValueError(f"data.{split}: {e}") from None
    if inner is not seq:
        log.info(
            "%s (data.%s): %d of %d steps lie outside the ground truth's span and are left out",
            seq.name,
            split,
            seq.num_steps - inner.num_steps,
            seq.num_steps,
        )
    return inner
