"""Small Lightning callbacks: a one-line summary per epoch in the run's log."""

from __future__ import annotations

import logging
import time

import lightning as L

log = logging.getLogger("nrio.train")


class EpochSummary(L.Callback):
    """Logs ``epoch N/M (s): train/loss=… val/ape_xy_rmse=…`` after every validation, so that
    batch logs without a live progress bar still show how training goes."""

    def __init__(self, keys: tuple[str, ...] = ("train/loss_epoch", "val/loss", "val/ape_xy_rmse")):
        self.keys = keys
        self._t0 = time.perf_counter()

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        m = trainer.callback_metrics
        vals = " ".join(f"{k}={float(m[k]):.4f}" for k in self.keys if k in m)
        log.info(
            "epoch %d/%d (%.0f s): %s",
            trainer.current_epoch + 1,
            trainer.max_epochs,
            time.perf_counter() - self._t0,
            vals,
        )
