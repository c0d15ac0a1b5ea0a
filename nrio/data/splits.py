"""Dataset splits from a data config (``root`` plus ``train``/``val``/``test`` lists)."""

from __future__ import annotations

from collections.abc import Mapping

from nrio.data.folder import read_split
from nrio.data.sequence import Sequence

SPLITS = ("train", "val", "test")


def load_splits(data_cfg: Mapping, splits: tuple[str, ...] = SPLITS) -> dict[str, list[Sequence]]:
    """Read the sequences of each requested split of a ``data=`` config group entry."""
    missing = [k for k in ("root", *splits) if k not in data_cfg]
    if missing:
        raise KeyError(f"data config lacks key(s) {missing} (has {sorted(data_cfg)})")
    cache = bool(data_cfg.get("cache", True))
    return {s: read_split(data_cfg["root"], list(data_cfg[s] or []), cache=cache) for s in splits}
