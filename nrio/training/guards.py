"""Guards against non-finite training losses: skip the step, abort after a few in a row.

Use in ``training_step`` (automatic optimisation)::

    if not self.nonfinite_guard.check(losses["loss"], self.global_step):
        return None  # Lightning skips backward and the optimiser step

One bad batch (an outlier window, a transient overflow) costs one step with a warning;
``max_consecutive`` bad steps in a row mean training has diverged, and a `FloatingPointError`
stops it with a message instead of silently writing NaN weights into the checkpoints.
"""

from __future__ import annotations

import logging
import math

import torch

log = logging.getLogger("nrio.train")


class NonFiniteGuard:
    """Counts non-finite losses; raises after ``max_consecutive`` in a row.

    Attributes:
        skipped: total steps skipped so far.
        consecutive: current run of non-finite losses.
    """

    def __init__(self, max_consecutive: int = 3):
        if int(max_consecutive) < 1:
            raise ValueError(f"max_consecutive must be >= 1, got {max_consecutive}")
        self.max_consecutive = int(max_consecutive)
        self.skipped = 0
        self.consecutive = 0

    def check(self, loss: torch.Tensor | float, step: int | None = None) -> bool:
        """True if ``loss`` is finite (train on it); False to skip the step.

        Raises:
            FloatingPointError: on the ``max_consecutive``-th non-finite loss in a row.
        """
        value = float(loss.detach()) if isinstance(loss, torch.Tensor) else float(loss)
        if math.isfinite(value):
            self.consecutive = 0
            return True
        self.consecutive += 1
        self.skipped += 1
        where = f" at step {step}" if step is not None else ""
        if self.consecutive >= self.max_consecutive:
            raise FloatingPointError(
                f"non-finite training loss ({value}){where}: {self.consecutive} steps in a row "
                f"(max_consecutive={self.max_consecutive}); training diverged - lower the "
                "learning rate or check the data"
            )
        log.warning(
            "non-finite training loss (%s)%s: step skipped (%d in a row, %d skipped in total)",
            value,
            where,
            self.consecutive,
            self.skipped,
        )
        return False
