"""ULS: least-squares body poses from multi-tag UWB ranges (the paper's Ceres baseline).

`FrameSolver` is one problem (anchors, tags, the body's geometry, `SolverOptions`) and solves
one frame: as ULS does (`FrameSolver.solve_uls`) or from a given pose (`FrameSolver.solve`,
ULS-kNN); `solve_poses` runs it over every frame of a sequence. All run the least-squares core
(`nrio.lsq.core`: parameterisation, residuals, robust losses, steps, linear start, mirror
test). Where the tags cannot fix the rotation (`rotation_observable`) the position alone is
solved, at the initial rotation, and `LSResult.rotation` is False. Frames that cannot be solved
are flagged in their status, never returned silently wrong.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from numbers import Real

import numpy as np
import torch
from torch import Tensor

from nrio.lsq import core
from nrio.lsq.core import (
    MIRROR_THRESHOLD,
    MIRROR_TOL,
    STATUS_AMBIGUOUS,
    STATUS_DEGENERATE,
    STATUS_INCONSISTENT,
    STATUS_OK,
    STATUS_TOO_FEW,
    operand,
)

STATUS_NAMES = {
    STATUS_OK: "ok",
    STATUS_TOO_FEW: "too_few_ranges",
    STATUS_DEGENERATE: "degenerate",
    STATUS_INCONSISTENT: "inconsistent",
    STATUS_AMBIGUOUS: "mirror_ambiguous",
}
TAG_LINE_TOL = 0.03  # m: tags all closer than this to one line (planar: point) fix no rotation
RESIDUALS = ("squared", "range")
ROBUST = (None, "huber", "cauchy")


@dataclass(frozen=True)
class SolverOptions:
    """The options of a least-squares problem (keyword arguments of `FrameSolver` and
    `solve_poses`, ``prior_uls`` of nrio-train), checked when made: a ValueError names the
    option.

    Attributes:
        residual: ``squared`` (the paper's: ||q - a||^2 - d^2) or ``range`` (||q - a|| - d).
        robust: None, ``huber`` or ``cauchy``, at ``robust_scale`` in the residual's units (m^2
            for squared, m for range).
        max_dop: frames whose dilution of precision exceeds this are flagged degenerate.
        max_residual: frames whose RMS range residual (m) at the solution exceeds this are
            flagged inconsistent (a diverged solve or gross outliers).
        min_anchors: frames whose ranges reach fewer distinct anchors than this are flagged too
            few (0: only the count of ranges against the unknowns is checked). With one or two
            anchors left four tags still give enough ranges, and a fit of low residual, for a
            pose that can be metres off.
        max_iters: LM iterations at most; a frame has converged when its relative cost decrease
            falls below ``tol`` or its largest update (metres, radians) below ``step_tol``.
        rotation: solve the rotation (True) or the position alone at the initial rotation
            (False); None: wherever the tags can fix it (`rotation_observable`).
        side: for coplanar anchors (6-DoF), the side of their plane the body is on: -1 below
            (the plane's normal points up in W), +1 above, None unknown. Each frame is solved
            from both sides; when the ranges fit both mirror images equally well
            (`nrio.lsq.core.resolve_mirror`) ``side`` picks one, and without it the frame is
            flagged ``mirror_ambiguous``.
        mirror_threshold: the cost gap (in units of the residual variance) that makes one
            mirror image clearly better: 10.83 is chi-square(1) at 0.999; mirror solutions
            whose tags lie closer than ``mirror_tol`` (m) are one solution.
    """

    residual: str = "squared"
    robust: str | None = None
    robust_scale: float = 0.1
    max_dop: float = 100.0
    max_residual: float = 1.0
    min_anchors: int = 0
    max_iters: int = 30
    tol: float = 1e-8
    step_tol: float = 1e-5
    rotation: bool | None = None
    side: float | None = None
    mirror_threshold: float = MIRROR_THRESHOLD
    mirror_tol: float = MIRROR_TOL

    def __post_init__(self):
        if self.residual not in RESIDUALS:
            raise ValueError(f"unknown residual {self.residual!r}; choose one of {RESIDUALS}")
        if self.robust not in ROBUST:
            raise ValueError(f"unknown robust loss {self.robust!r}; choose one of {ROBUST}")
        if self.side not in (None, -1, 1):
            raise ValueError(f"side must be null, -1 or +1, not {self.side!r}")
        for field in dataclasses.fields(self):  # numbers as the kernels' types (numba's)
            value, kind = getattr(self, field.name), {"float": float, "int": int}.get(field.type)
            if kind is None:
                continue
            if isinstance(value, bool) or not isinstance(value, Real) or kind(value) != value:
                what = "an integer" if kind is int else "a number"
                raise ValueError(f"{field.name} must be {what}, not {value!r}")
            object.__setattr__(self, field.name, kind(value))
        if self.min_anchors < 0:
            raise ValueError(f"min_anchors must be an integer >= 0, not {self.min_anchors!r}")


def operands(ranges, mask) -> tuple[np.ndarray, np.ndarray]:
    """The kernels' operands of frames [..., M, A]: the ranges d (0 where not valid: masked
    out, not finite or not positive) and the mask wm [..., M*A], both float64."""
    ranges = np.asarray(ranges, dtype=np.float64)  # float64 before squaring
    mask = np.asarray(mask, dtype=bool) & np.isfinite(ranges) & (ranges > 0)
    return np.where(mask, ranges, 0.0), mask.reshape(*mask.shape[:-2], -1).astype(np.float64)


def rotation_observable(tags_b, planar: bool, tol: float | None = None) -> bool:
    """Whether ranges from the tags ``tags_b`` [M, 3] (lever arms in B) can fix the rotation.

    6-DoF: the tags must not all lie within ``tol`` of one line (one or two tags never fix it);
    planar (yaw only): their horizontal positions must not all lie within ``tol`` of one point.
    """
    tol = TAG_LINE_TOL if tol is None else tol
    t = np.asarray(tags_b, dtype=np.float64).reshape(-1, 3)
    if planar:
        xy = t[:, :2] - t[:, :2].mean(0)
        return bool(len(t) >= 2 and np.linalg.norm(xy, axis=1).max() >= tol)
    if len(t) < 3:
        return False
    c = t - t.mean(0)
    axis = np.linalg.svd(c, full_matrices=False)[2][0]
    off_line = c - np.outer(c @ axis, axis)
    return bool(np.linalg.norm(off_line, axis=1).max() >= tol)


class FrameSolver:
    """One least-squares problem, set up once: anchors ``anchors_w`` [A, 3] in W, tag lever arms
    ``tags_b`` [M, 3] in B, ``planar`` (x, y, yaw at the body height ``height``) or 6-DoF, and
    the options (`SolverOptions`). ``setup`` is the kernels' description of it, ``rotation``
    whether it solves the rotation and ``kernels`` what runs it: the compiled `nrio.lsq.core`.
    """

    def __init__(self, anchors_w, tags_b, *, planar: bool = False, height=None, **options):
        if planar and height is None:
            raise ValueError("planar solving needs the body height")
        self.options = SolverOptions(**options)
        rotation = self.options.rotation
        self.rotation = rotation_observable(tags_b, planar) if rotation is None else bool(rotation)
        self.kernels = core
        self.setup = core.make_setup(anchors_w, tags_b, planar, height, self.rotation, self.options)

    def solve(self, ranges: np.ndarray, mask: np.ndarray, init: np.ndarray):
        """One frame from the pose ``init`` [7]: ranges, mask [M, A] -> (pose [7], status,
        valid ranges, dop); too few ranges: ``init``, STATUS_TOO_FEW, n, inf."""
        d, wm = operands(ranges, mask)
        pose = np.empty(7)
        status, _, dop, _ = self.kernels.refine(self.setup, d, wm, operand(init), pose)
        return pose, int(status), int(wm.sum()), float(dop)

    def solve_uls(self, ranges: np.ndarray, mask: np.ndarray, init: np.ndarray | None = None):
        """One frame as `solve_poses` solves it (from the linear start unless ``init`` [7] is
        given and finite; the mirror test) -> (pose [7], status, valid ranges, dop)."""
        d, wm = operands(ranges, mask)
        pose = np.empty(7)
        start = np.full(7, np.nan) if init is None else operand(init)
        status, _, dop, _ = self.kernels.solve_frame(self.setup, d, wm, start, pose)
        return pose, int(status), int(wm.sum()), float(dop)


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
    planar: bool = False,
    height: float | None = None,
    init: Tensor | None = None,
    dtype: torch.dtype = torch.float64,
    **options,
) -> LSResult:
    """Solve the body pose of every frame from its ranges: one `FrameSolver` problem run over
    the frames.

    Args:
        ranges: [T, M, A] ranges in metres (ignored where ``mask`` is False).
        mask: [T, M, A] validity.
        anchors_w: [A, 3] anchor positions in W; tags_b: [M, 3] tag lever arms in B.
        planar: solve x, y, yaw at body height ``height`` instead of 6-DoF.
        init: optional [T, 7] initial poses (rows with NaN fall back to the linear start).
        dtype: of the returned poses, cost and dop (the solve runs in float64).
        **options: `SolverOptions`.
    """
    d, wm = operands(_numpy(ranges), _numpy(mask, bool))
    T = len(d)
    solver = FrameSolver(_numpy(anchors_w), _numpy(tags_b), planar=planar, height=height, **options)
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
