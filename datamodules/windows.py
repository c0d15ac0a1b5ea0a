"""Windows of K consecutive steps of prepared sequences (RoNIN's two-level design: load each
recording once, then sample windows from it)."""

from __future__ import annotations

from collections.abc import Mapping

import lightning as L
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, Sampler
from torchdata.stateful_dataloader import StatefulDataLoader

from nrio.data.splits import load_splits
from nrio.lsq.bias import PairBias
from nrio.training.prepare import (
    IMU_KEYS,
    STATIC_KEYS,
    STEP_KEYS,
    imu_slots_used,
    prepare_sequence,
)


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


class EpochShuffleSampler(Sampler[int]):
    """A shuffle whose order is a pure function of ``(seed, epoch)``, resumable mid-epoch.

    Lightning's fit loop calls `set_epoch` before every epoch (also through its
    `DistributedSamplerWrapper` under DDP); a `RandomSampler` instead draws each epoch from a
    generator whose state no checkpoint carries, so a resumed run would see other epoch orders.

    The sampler is also `Stateful` for torchdata's `StatefulDataLoader`: its state is the epoch
    and the position within that epoch's permutation. The permutation is drawn lazily, at the
    first index taken from an iterator: on a resume Lightning creates the iterator (and loads
    the state) before it calls `set_epoch`. A saved position is only used if it belongs to the
    epoch being started (a checkpoint written at the end of an epoch starts the next one at 0).

    With ``world_size > 1`` (DDP without Lightning's sampler replacement) rank ``r`` takes
    ``perm[r::world_size]`` of the epoch's permutation (its tail cut to a multiple of
    ``world_size``): batch ``j`` of all ranks together holds the windows of batch ``j`` of a
    single process whose batch is ``world_size`` times larger.
    """

    def __init__(self, n: int, seed: int = 0, epoch: int = 0, rank: int = 0, world_size: int = 1):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in [0, world_size={world_size})")
        self.n, self.seed, self.epoch = int(n), int(seed), int(epoch)
        self.rank, self.world_size = int(rank), int(world_size)
        self._live = (self.epoch, 0)  # (epoch, indices yielded) of the newest iterator
        self._resume: tuple[int, int] | None = None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def permutation(self, epoch: int | None = None) -> list[int]:
        epoch = self.epoch if epoch is None else int(epoch)
        mixed = np.random.SeedSequence([self.seed, epoch]).generate_state(1, dtype=np.uint64)[0]
        g = torch.Generator().manual_seed(int(mixed) & 0x7FFF_FFFF_FFFF_FFFF)
        return torch.randperm(self.n, generator=g).tolist()

    def __iter__(self):
        epoch, start = self.epoch, 0
        if self._resume is not None:
            saved_epoch, saved_pos = self._resume
            self._resume = None
            if saved_epoch == epoch:
                start = saved_pos
        perm = self.permutation(epoch)[: len(self) * self.world_size][self.rank :: self.world_size]
        self._live = (epoch, start)
        for i in range(start, len(perm)):
            self._live = (epoch, i + 1)
            yield perm[i]

    def __len__(self) -> int:
        return self.n // self.world_size

    def state_dict(self) -> dict[str, int]:
        return {
            "seed": self.seed,
            "world_size": self.world_size,
            "epoch": self._live[0],
            "position": self._live[1],
        }

    def load_state_dict(self, state: Mapping) -> None:
        if int(state["seed"]) != self.seed:
            raise ValueError(
                f"the checkpoint's training shuffle has seed {state['seed']}, this run {self.seed}"
            )
        if int(state.get("world_size", 1)) != self.world_size:  # other shards: restart the epoch
            self._resume = None
            return
        self._resume = (int(state["epoch"]), int(state["position"]))


def collate_windows(items: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    """Stack items, padding tags (M), anchors (A) and IMU samples per step (S) to the largest
    of the batch (padding is masked: ``mask``, ``tag_valid``, ``imu_mask``); S is the most
    samples any step of the batch holds (`imu_slots_used`)."""
    M = max(it["tags_b"].shape[0] for it in items)
    A = max(it["anchors_w"].shape[0] for it in items)
    S = max((imu_slots_used(it["imu_mask"]) for it in items if "imu_mask" in it), default=0)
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
                v = torch.nn.functional.pad(v[:, :S], (0, 0, 0, S - min(S, v.shape[1])))
            elif key in IMU_KEYS:  # [K, s]
                v = torch.nn.functional.pad(v[:, :S], (0, S - min(S, v.shape[1])))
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
        range_bias: ``"mean"`` / ``"median"``: fit a constant bias per tag-anchor pair on the
            train split against its ground truth (`nrio.lsq.bias.PairBias`, as ULS-calib) and
            remove it from every split's ranges before they are prepared (``range_bias`` holds
            the fitted table; ``sequences`` keep the raw ranges, for the baselines);
            ``"installation"``: also fit each anchor's position and move the anchors of every
            split by it; None: off.
        num_workers: DataLoader workers (0: in the main process, deterministic and cheap here).
        seed: seed of the training shuffle (epoch ``e`` is shuffled by ``(seed, e)`` alone).

    The training loader is a torchdata `StatefulDataLoader`: its position within an epoch goes
    into Lightning's checkpoints, so a run resumed mid-epoch continues with the next batch
    instead of replaying the epoch (docs/training.md). Under DDP ``batch_size`` is per process.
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
        range_bias: str | None = None,
    ):
        super().__init__()
        self.data_cfg = dict(data)
        self.window, self.stride, self.batch_size = window, stride, batch_size
        self.val_window = val_window or window
        self.uls = dict(uls or {})
        self.num_workers, self.seed = num_workers, seed
        self.range_bias_estimator = range_bias
        self.range_bias: PairBias | None = None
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
        if not self.sequences.get("train"):
            raise ValueError("data.train is empty: nothing to train on")
        if self.range_bias_estimator:
            self.range_bias = PairBias(self.range_bias_estimator).fit(self.sequences["train"])
        for split, seqs in self.sequences.items():
            if split not in ("train", "val"):  # windows come from these; test runs online
                continue
            self.prepared[split] = [
                prepare_sequence(s, self.uls, range_bias=self.range_bias) for s in seqs
            ]

    def train_dataloader(self) -> StatefulDataLoader:
        ds = WindowDataset(self.prepared["train"], self.window, self.stride)
        if len(ds) == 0:
            raise ValueError(f"no training window of {self.window} steps fits the train sequences")
        # An explicit generator: the loader's base seed is drawn from it, not from the global
        # torch RNG (whose draws would otherwise depend on when the iterator is created).
        g = torch.Generator().manual_seed(self.seed)
        rank, world = self._shard()
        sampler = EpochShuffleSampler(len(ds), self.seed, self._current_epoch(), rank, world)
        if len(sampler) == 0:
            raise ValueError(f"{len(ds)} training windows cannot be shared by {world} processes")
        return StatefulDataLoader(
            ds,
            batch_size=self.batch_size,
            sampler=sampler,
            generator=g,
            collate_fn=collate_windows,
            num_workers=self.num_workers,
            drop_last=len(sampler) > self.batch_size,
        )

    def _shard(self) -> tuple[int, int]:
        """(rank, world size) that the training sampler shards by itself: the trainer's under
        DDP with ``use_distributed_sampler: false`` (conf/trainer/ddp*.yaml), else (0, 1) (one
        process, or Lightning wraps the sampler in its `DistributedSamplerWrapper`)."""
        trainer = getattr(self, "trainer", None)
        if trainer is None or trainer.world_size == 1:
            return 0, 1
        connector = getattr(trainer, "_accelerator_connector", None)
        if getattr(connector, "use_distributed_sampler", True):
            return 0, 1
        return int(trainer.global_rank), int(trainer.world_size)

    def _current_epoch(self) -> int:
        """The trainer's epoch (restored from a checkpoint on a resume), 0 without a trainer."""
        trainer = getattr(self, "trainer", None)
        return int(trainer.current_epoch) if trainer is not None else 0

    def val_dataloader(self) -> DataLoader:
        ds = WindowDataset(self.prepared.get("val", []), self.val_window, self.val_window)
        return DataLoader(
            ds,
            batch_size=self.batch_size,
            shuffle=False,
            collate_fn=collate_windows,
            num_workers=self.num_workers,
        )
