"""Windows of K consecutive steps of prepared sequences (RoNIN's two-level design: load each
recording once, then sample windows from it)."""

from __future__ import annotations

from collections.abc import Mapping

import lightning as L
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from nrio.data.splits import load_splits
from nrio.training.prepare import IMU_KEYS, STATIC_KEYS, STEP_KEYS, prepare_sequence


class WindowDataset(Dataset):
    """All windows ``[s, s + length)`` with ``s`` a multiple of ``stride`` of each sequence."""

    def __init__(self, prepared: list[dict[str, Tensor]], length: int, stride: int):
        if length < 1 or stride < 1:
            raise ValueError(f"window length and stride must be >= 1, got {length}, {stride}")
        self.prepared, self.length = prepared, length
        self.index = [
            (i, s)
            for i, p in enumerate(prepared)
            for s in range(0, max(len(p["ranges"]) - length, 0) + 1, stride)
            if len(p["ranges"]) >= length
        ]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        seq, s = self.index[i]
        p = self.prepared[seq]
        item = {k: p[k][s : s + self.length] for k in STEP_KEYS if k in p}
        item.update({k: p[k] for k in STATIC_KEYS})
        item["seq_index"] = torch.tensor(seq)
        item["start"] = torch.tensor(s)
        return item


def collate_windows(items: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    """Stack items, padding tags (M), anchors (A) and IMU samples per step (S) to the largest
    of the batch (padding is masked: ``mask``, ``tag_valid``, ``imu_mask``)."""
    M = max(it["tags_b"].shape[0] for it in items)
    A = max(it["anchors_w"].shape[0] for it in items)
    S = max((it["imu"].shape[1] for it in items if "imu" in it), default=0)
    keys = set(items[0])
    for it in items[1:]:
        if set(it) != keys:
            raise ValueError(
                "windows of one batch carry different data (IMU in some sequences only?): "
                f"{sorted(keys ^ set(it))}"
            )
    out: dict[str, Tensor] = {}
    for key in items[0]:
        vals = []
        for it in items:
            v = it[key]
            if key in ("ranges", "mask"):  # [K, m, a]
                v = torch.nn.functional.pad(v, (0, A - v.shape[2], 0, M - v.shape[1]))
            elif key == "anchors_w":
                v = torch.nn.functional.pad(v, (0, 0, 0, A - v.shape[0]))
            elif key in ("tags_b",):
                v = torch.nn.functional.pad(v, (0, 0, 0, M - v.shape[0]))
            elif key == "tag_valid":
                v = torch.nn.functional.pad(v, (0, M - v.shape[0]))
            elif key == "imu":  # [K, s, 6]
                v = torch.nn.functional.pad(v, (0, 0, 0, S - v.shape[1]))
            elif key in IMU_KEYS:  # [K, s]
                v = torch.nn.functional.pad(v, (0, S - v.shape[1]))
            vals.append(v)
        out[key] = torch.stack(vals)
    return out


class WindowDataModule(L.LightningDataModule):
    """Loads a dataset's splits once, prepares them and serves windows.

    Args:
        data: a ``data=`` config (``root``, ``train``, ``val``, ``test``).
        window: steps per training window (K).
        stride: steps between the starts of consecutive training windows.
        batch_size: windows per batch.
        val_window: steps per validation window (default: ``window``); validation windows do
            not overlap.
        uls: keyword arguments of the least-squares prior (`nrio.lsq.uls.solve_poses`).
        num_workers: DataLoader workers (0: in the main process, deterministic and cheap here).
        seed: seed of the training shuffle.
    """

    def __init__(
        self,
        data: Mapping,
        window: int = 32,
        stride: int = 8,
        batch_size: int = 32,
        val_window: int | None = None,
        uls: Mapping | None = None,
        num_workers: int = 0,
        seed: int = 0,
    ):
        super().__init__()
        self.data_cfg = dict(data)
        self.window, self.stride, self.batch_size = window, stride, batch_size
        self.val_window = val_window or window
        self.uls = dict(uls or {})
        self.num_workers, self.seed = num_workers, seed
        self.sequences: dict[str, list] = {}
        self.prepared: dict[str, list[dict[str, Tensor]]] = {}

    def setup(self, stage: str | None = None) -> None:
        if self.sequences:
            return
        self.sequences = load_splits(self.data_cfg)
        for split, seqs in self.sequences.items():
            if split in ("train", "val"):
                missing = [s.name for s in seqs if not s.has_gt]
                if missing:
                    raise ValueError(f"{split} sequences without ground truth: {missing}")
            self.prepared[split] = [prepare_sequence(s, self.uls) for s in seqs]
        if not self.prepared["train"]:
            raise ValueError("data.train is empty: nothing to train on")

    def train_dataloader(self) -> DataLoader:
        ds = WindowDataset(self.prepared["train"], self.window, self.stride)
        if len(ds) == 0:
            raise ValueError(f"no training window of {self.window} steps fits the train sequences")
        g = torch.Generator().manual_seed(self.seed)
        return DataLoader(
            ds,
            batch_size=self.batch_size,
            shuffle=True,
            generator=g,
            collate_fn=collate_windows,
            num_workers=self.num_workers,
            drop_last=len(ds) > self.batch_size,
        )

    def val_dataloader(self) -> DataLoader:
        ds = WindowDataset(self.prepared.get("val", []), self.val_window, self.val_window)
        return DataLoader(
            ds,
            batch_size=self.batch_size,
            shuffle=False,
            collate_fn=collate_windows,
            num_workers=self.num_workers,
        )
