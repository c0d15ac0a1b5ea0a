"""Classical baselines on least squares: ULS (the paper's) and ULS-calib (bias-corrected)."""

from __future__ import annotations

import numpy as np
import torch

from nrio.data.sequence import Sequence
from nrio.data.steps import ASYNC_FILL, assemble_steps, step_fill
from nrio.data.trajectory import Trajectory, hold_last_valid
from nrio.lsq.bias import PairBias
from nrio.lsq.uls import solve_sequence

HOLD_S = 0.25  # s: held ranges of asynchronous steps for a filter's ULS start (`held_steps`)


def held_steps(seq: Sequence, hold_s: float = HOLD_S) -> Sequence:
    """The steps a filter's ULS start solves: the sequence's own, or for asynchronous ranges
    (`nrio.data.steps.step_fill` below one half) each pair's latest range at each step, at
    most ``hold_s`` old (`nrio.data.steps.assemble_steps`)."""
    if step_fill(seq.t, seq.mask) >= ASYNC_FILL:
        return seq
    return assemble_steps(seq, seq.t, hold_s)


class ULS:
    """Per-frame least squares from the ranges of each step (no temporal model).

    Frames the solver flags (too few ranges, degenerate geometry, mirror-ambiguous) are marked
    invalid and carry the last valid pose forward. ``side`` (-1 / +1, coplanar anchors only)
    overrides the sequences' ``body_side``. With tags that cannot fix the rotation (one tag, or
    tags on a line) the position alone is solved and the rotation is not scored.
    """

    needs_training = False

    def __init__(
        self,
        name: str = "uls",
        residual: str = "squared",
        robust: str | None = None,
        robust_scale: float = 0.1,
        max_dop: float = 100.0,
        max_residual: float = 1.0,
        side: float | None = None,
        dtype: str = "float64",
    ):
        self.name = name
        self.solver_kw = dict(
            residual=residual,
            robust=robust,
            robust_scale=robust_scale,
            max_dop=max_dop,
            max_residual=max_residual,
            side=side,
            dtype=getattr(torch, dtype),
        )

    def fit(self, train: list[Sequence]) -> ULS:
        return self

    def prepared(self, seq: Sequence) -> Sequence:
        """The sequence the solver reads (ULS-calib: its ranges and anchors calibrated)."""
        return seq

    def estimate(self, seq: Sequence) -> Trajectory:
        res = solve_sequence(self.prepared(seq), **self.solver_kw)
        valid = res.valid.numpy()
        poses = hold_last_valid(res.poses.double().numpy(), valid)
        info = {
            "status": res.status.numpy(),
            "num_ranges": res.num_ranges.numpy(),
            "dop": res.dop.double().numpy(),
        }
        return Trajectory(seq.t, poses, valid, info, rot_valid=np.full(len(valid), res.rotation))


class ULSCalib(ULS):
    """ULS after subtracting a constant per tag-anchor pair bias fitted on the training split
    (``bias_estimator``: median, mean, or installation: the anchors' positions fitted too;
    `nrio.lsq.bias.PairBias`)."""

    needs_training = True

    def __init__(self, name: str = "uls_calib", bias_estimator: str = "median", **kw):
        super().__init__(name=name, **kw)
        self.bias = PairBias(bias_estimator)
        self.fitted = False

    def fit(self, train: list[Sequence]) -> ULSCalib:
        self.bias.fit(train)
        self.fitted = True
        return self

    def prepared(self, seq: Sequence) -> Sequence:
        if not self.fitted:
            raise RuntimeError(f"{self.name}: call fit() on the training sequences first")
        return self.bias.corrected(seq)
