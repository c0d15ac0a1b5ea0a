"""Small Lightning callbacks: a one-line summary per epoch in the run's log, a stop for a run
whose validation error has diverged, and the weights' exponential moving average."""

from __future__ import annotations

import logging
import math
import time

import lightning as L
from lightning.pytorch.callbacks import EMAWeightAveraging

log = logging.getLogger("nrio.train")


class EpochSummary(L.Callback):
    """Logs ``epoch N/M (s): train/loss=… val/ape_xy_rmse=…`` at the end of every training
    epoch, so that batch logs without a live progress bar still show how training goes. The
    epoch's validation runs before its training metrics are reduced, so only this hook sees
    both of the epoch's own."""

    def __init__(self, keys: tuple[str, ...] = ("train/loss_epoch", "val/loss", "val/ape_xy_rmse")):
        self.keys = keys
        self._t0 = time.perf_counter()

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        m = trainer.callback_metrics
        vals = " ".join(f"{k}={float(m[k]):.4f}" for k in self.keys if k in m)
        log.info(
            "epoch %d/%d (%.0f s): %s",
            trainer.current_epoch + 1,
            trainer.max_epochs,
            time.perf_counter() - self._t0,
            vals,
        )


class DivergenceStop(L.Callback):
    """Stops training once the monitored validation metric has been non-finite or above
    ``factor`` × its best value so far for ``patience`` validations in a row.

    An unrolled window can run away (the state's velocity and bias feeding back through the
    steps; the run that set the defaults: docs/results/log/training-setup.md). The best
    checkpoint is kept either way (nrio-train evaluates it); this only stops the waste, and says
    so in the log and in ``metrics.json`` (``<model>/train/diverged_epoch``, the 1-based epoch
    it stopped after).
    """

    def __init__(self, monitor: str = "val/ape_xy_rmse", factor: float = 10.0, patience: int = 3):
        if not (isinstance(factor, (int, float)) and factor >= 1.0):
            raise ValueError(f"DivergenceStop: factor must be a number >= 1, not {factor!r}")
        if isinstance(patience, bool) or not isinstance(patience, int) or patience < 1:
            raise ValueError(f"DivergenceStop: patience must be an integer >= 1, not {patience!r}")
        self.monitor, self.factor, self.patience = monitor, float(factor), patience
        self.best = math.inf
        self.count = 0
        self.stopped_epoch: int | None = None

    def _diverged(self, value: float) -> bool:
        """Updates the best value and the run of bad validations; whether to stop."""
        if math.isfinite(value) and value <= self.factor * self.best:
            self.best = min(self.best, value)
            self.count = 0
        else:
            self.count += 1
        return self.count >= self.patience

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or self.monitor not in trainer.callback_metrics:
            return
        value = float(trainer.callback_metrics[self.monitor])
        stop = trainer.strategy.reduce_boolean_decision(self._diverged(value), all=False)
        if stop and not trainer.should_stop:
            trainer.should_stop = True
            self.stopped_epoch = trainer.current_epoch + 1
            log.warning(
                "training diverged: %s = %.4g after epoch %d, above %g x its best (%.4g) or "
                "not finite for %d validations in a row; stopping (the best checkpoint is kept "
                "and evaluated)",
                self.monitor,
                value,
                self.stopped_epoch,
                self.factor,
                self.best,
                self.patience,
            )

    def state_dict(self) -> dict:
        return {"best": self.best, "count": self.count, "stopped_epoch": self.stopped_epoch}

    def load_state_dict(self, state_dict: dict) -> None:
        self.best = state_dict["best"]
        self.count = state_dict["count"]
        self.stopped_epoch = state_dict["stopped_epoch"]


def weight_ema(decay: float | None = None, start_step: int = 0) -> EMAWeightAveraging | None:
    """An exponential moving average of the weights (Lightning's `EMAWeightAveraging`), or
    ``None`` (no callback) where ``decay`` is null, the default.

    The average is updated after every optimiser step from ``start_step`` on. Validation, and
    so the checkpoint's choice, runs on the averaged weights; the checkpoints' ``state_dict``
    holds them (the raw weights travel beside it for a resume), so nrio-train's evaluation and
    nrio-predict use the average. The average's time constant is 1 / (1 - decay) steps: size it
    against the run's steps (experiment=tunnel: 17 steps an epoch, 340 in all).
    """
    if decay is None:
        return None
    if isinstance(decay, bool) or not isinstance(decay, (int, float)) or not 0.0 < decay < 1.0:
        raise ValueError(f"callbacks.ema: decay must be a number in (0, 1) or null, not {decay!r}")
    if isinstance(start_step, bool) or not isinstance(start_step, int) or start_step < 0:
        raise ValueError(f"callbacks.ema: start_step must be an integer >= 0, not {start_step!r}")
    return EMAWeightAveraging(decay=float(decay), update_starting_at_step=start_step)
