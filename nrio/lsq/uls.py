"""ULS: least-squares pose from multi-tag UWB ranges, every frame of a sequence (the paper's
Ceres baseline).

`solve_poses` runs the least-squares core (`nrio.lsq.core`, which documents the
parameterisation, residuals, robust losses, steps, linear start and mirror test) over the
frames: each frame from a closed-form linear initialisation (per-tag multilateration, then a
rigid fit of the tags' body positions onto them), or a given pose, by Levenberg-Marquardt with
analytic Jacobians. Where the tags cannot fix the rotation (one tag, or all tags within
`TAG_LINE_TOL` of a line; planar: of one point), only the position is solved at a fixed
rotation (the initial pose's, else identity), and `LSResult.rotation` is False: the returned
rotation is no estimate.

Frames that cannot be solved are flagged in `LSResult.status`, never returned silently wrong.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from nrio.lsq.core import (
    STATUS_AMBIGUOUS,
    STATUS_DEGENERATE,
    STATUS_INCONSISTENT,
    STATUS_OK,
    STATUS_TOO_FEW,
    operand,
)
from nrio.lsq.frame import FrameSolver, operands

STATUS_NAMES = {
    STATUS_OK: "ok",
    STATUS_TOO_FEW: "too_few_ranges",
    STATUS_DEGENERATE: "degenerate",
    STATUS_INCONSISTENT: "inconsistent",
    STATUS_AMBIGUOUS: "mirror_ambiguous",
}


@dataclass
class LSResult:
    """Solutions for T frames.

    Attributes:
        poses: [T, 7] x y z qx qy qz qw of B in W (finite everywhere; for frames flagged too
            few it is the initial pose, not a solution).
        status: [T] int8, one of STATUS_*; ``valid`` is ``status == STATUS_OK``.
        num_ranges: [T] valid ranges used per frame.
        cost: [T] final sum of squared (robustified) residuals.
        dop: [T] position dilution of precision sqrt(tr((J^T J)^-1)) of the range residual at
            the solution: the position RMSE per metre of range noise (CRLB with sigma = 1).
        iterations: LM iterations run (the most of any frame).
        rotation: whether the rotation was solved; False: position only (the tags cannot fix
            it, `rotation_observable`), and the poses' rotation is the initial one.
    """

    poses: Tensor
    status: Tensor
    num_ranges: Tensor
    cost: Tensor
    dop: Tensor
    iterations: int
    rotation: bool = True

    @property
    def valid(self) -> Tensor:
        return self.status == STATUS_OK


def _numpy(x, dtype=np.float64) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    return np.ascontiguousarray(x, dtype=dtype)


def solve_poses(
    ranges: Tensor,
    mask: Tensor,
    anchors_w: Tensor,
    tags_b: Tensor,
    *,
    init: Tensor | None = None,
    dtype: torch.dtype = torch.float64,
    **options,
) -> LSResult:
    """Solve the body pose of every frame from its ranges: one `FrameSolver` problem (its
    options, keyword-only, with their defaults there) run over the frames.

    Args:
        ranges: [T, M, A] ranges in metres (ignored where ``mask`` is False).
        mask: [T, M, A] validity.
        anchors_w: [A, 3] anchor positions in W.
        tags_b: [M, 3] tag lever arms in B.
        planar: solve x, y, yaw at body height ``height`` instead of 6-DoF.
        residual: ``"squared"`` or ``"range"``.
        robust: None, ``"huber"`` or ``"cauchy"``; ``robust_scale`` in the residual's units
            (m^2 for squared, m for range).
        init: optional [T, 7] initial poses (rows with NaN fall back to the linear init).
        max_iters: LM iterations at most.
        tol: a frame has converged when its relative cost decrease falls below this ...
        step_tol: ... or its largest update (metres, radians) falls below this.
        max_dop: frames whose dilution of precision exceeds this are flagged degenerate.
        max_residual: frames whose RMS range residual ||q - a|| - d (m) at the solution exceeds
            this are flagged inconsistent (a diverged solve or gross outliers).
        min_anchors: frames whose ranges reach fewer distinct anchors than this are flagged
            too few (0: only the count of ranges against the unknowns is checked). With one or
            two anchors left the four tags still give enough ranges, and a fit of low residual,
            for a pose that can be metres off.
        side: for coplanar anchors (6-DoF), a prior on the side of their plane the body is on:
            -1 below (the plane's normal points up in W), +1 above, None unknown. Each frame is
            solved from both sides; when the ranges fit both mirror images equally well (see
            `nrio.lsq.core.resolve_mirror`) ``side`` picks one, and without it the frame is
            flagged ``mirror_ambiguous``.
        rotation: solve the rotation (True) or the position alone at the initial rotation
            (False); None: wherever the tags can fix it (`rotation_observable`).
        mirror_threshold: the cost gap (in units of the residual variance) that makes one
            mirror image clearly better: 10.83 is chi-square(1) at 0.999.
        mirror_tol: mirror solutions whose tags lie closer than this (m) are one solution.
        dtype: of the returned poses, cost and dop (the solve runs in float64).
    """
    d, wm = operands(_numpy(ranges), _numpy(mask, bool))
    T = len(d)
    solver = FrameSolver(_numpy(anchors_w), _numpy(tags_b), **options)
    start = np.full((T, 7), np.nan) if init is None else operand(_numpy(init)).reshape(T, 7)
    poses, cost, dop = np.empty((T, 7)), np.empty(T), np.empty(T)
    status, iters = np.empty(T, dtype=np.int8), np.zeros(T, dtype=np.int64)
    solver.kernels.solve_frames(solver.setup, d, wm, start, poses, status, cost, dop, iters)
    return LSResult(
        torch.from_numpy(poses).to(dtype),
        torch.from_numpy(status),
        torch.from_numpy(wm.sum(-1).astype(np.int64)),
        torch.from_numpy(cost).to(dtype),
        torch.from_numpy(dop).to(dtype),
        int(iters.max(initial=0)),
        bool(solver.rotation),
    )


def solve_sequence(seq, ranges=None, **kw) -> LSResult:
    """`solve_poses` on every step of a `Sequence` (numpy in), with its metadata: planar and
    height, and ``body_side`` as ``side`` unless ``kw`` gives one.

    Args:
        seq: the sequence.
        ranges: optional [T, M, A] ranges to use instead of ``seq.ranges`` (e.g. bias-corrected).
        **kw: any other `solve_poses` argument.
    """
    if kw.get("side") is None:
        kw["side"] = seq.meta.side
    return solve_poses(
        seq.ranges if ranges is None else ranges,
        seq.mask,
        seq.anchors_w,
        seq.tags_b,
        planar=seq.meta.planar,
        height=seq.meta.height,
        **kw,
    )
