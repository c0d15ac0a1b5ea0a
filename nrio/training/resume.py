"""Deterministic resume: the random number generators' states travel with the checkpoints.

Lightning restores weights, optimiser, scheduler, loop counters and (with a stateful loader) the
position within an epoch, but not the global RNGs that training draws from: the start-pose
noise of `NRIOModule.initial_pose`, the augmentations, dropout. `RNGStateCallback` saves the
torch (and CUDA), NumPy and Python states with every checkpoint (a callback's ``state_dict`` goes
into the checkpoint by itself) and puts them back when a resumed run starts training, so that an
interrupted-and-resumed run draws the numbers the uninterrupted one would have drawn.

Under DDP every rank has its own streams: the states of all ranks are gathered when a checkpoint
is written and each rank gets its own back (rank 0's if the world size changed).
"""

from __future__ import annotations

import logging
import random
from typing import Any

import lightning as L
import numpy as np
import torch

log = logging.getLogger("nrio.train")


def capture_rng_state() -> dict[str, Any]:
    """The process's torch/CUDA/NumPy/Python RNG states, as tensors and ints only (loadable with
    ``torch.load(weights_only=True)``)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": str(name),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {
            "version": int(version),
            "internal": torch.tensor(internal, dtype=torch.int64),
            "gauss": gauss,
        },
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of `capture_rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(
        (
            n["name"],
            n["keys"].numpy().astype(np.uint32),
            n["pos"],
            n["has_gauss"],
            n["cached_gaussian"],
        )
    )
    p = state["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["internal"].tolist()), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _distributed() -> bool:
    return torch.distributed.is_available() and torch.distributed.is_initialized()


class RNGStateCallback(L.Callback):
    """Saves the RNG states with each checkpoint; restores them when a resumed fit starts.

    The states are applied in ``on_train_start`` (not in ``load_state_dict``), after Lightning's
    own set-up, so that nothing between the restore and the first resumed batch draws from them.
    """

    def __init__(self) -> None:
        self._pending: dict[str, Any] | None = None

    def state_dict(self) -> dict[str, Any]:
        state = capture_rng_state()
        ranks = [state]
        if _distributed() and torch.distributed.get_world_size() > 1:
            # every rank writes a checkpoint's state at the same time (rank 0 saves the file)
            ranks = [None] * torch.distributed.get_world_size()
            torch.distributed.all_gather_object(ranks, state)
        return {"version": 1, "ranks": ranks}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._pending = state_dict

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._pending is None:
            return
        ranks = self._pending["ranks"]
        rank = trainer.global_rank
        if len(ranks) != trainer.world_size:
            log.warning(
                "checkpoint RNG states are from %d process(es), this run has %d: "
                "every rank starts from rank 0's (the resumed run will not replay the original)",
                len(ranks),
                trainer.world_size,
            )
            rank = 0
        restore_rng_state(ranks[rank])
        self._pending = None
