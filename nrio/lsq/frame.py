"""One frame at a time: `FrameSolver`, the least-squares core (`nrio.lsq.core`) on a frame.

Online methods that solve one step at a time use it: ULS-kNN (`solve`, from the previous
estimate) and the Localizer's ULS prior (`solve_uls`, the frame exactly as
`nrio.lsq.uls.solve_poses` solves it: linear start, mirror test). Both run the core's kernels,
the same as `solve_poses` over a sequence.
"""

from __future__ import annotations

import numpy as np

from nrio.lsq import core
from nrio.lsq.core import MIRROR_THRESHOLD, MIRROR_TOL, operand

TAG_LINE_TOL = 0.03  # m: tags all closer than this to one line (planar: point) fix no rotation
RESIDUALS = ("squared", "range")
ROBUST = (None, "huber", "cauchy")


def check_options(residual: str, robust: str | None, planar: bool, height: float | None) -> None:
    """Raise ValueError, naming the option, for an unknown residual or robust loss."""
    if residual not in RESIDUALS:
        raise ValueError(f"unknown residual {residual!r}; choose one of {RESIDUALS}")
    if robust not in ROBUST:
        raise ValueError(f"unknown robust loss {robust!r}; choose one of {ROBUST}")
    if planar and height is None:
        raise ValueError("planar solving needs the body height")


def check_min_anchors(min_anchors) -> None:
    """Raise ValueError, naming the option, unless ``min_anchors`` is an integer >= 0."""
    if isinstance(min_anchors, bool) or not isinstance(min_anchors, int) or min_anchors < 0:
        raise ValueError(f"min_anchors must be an integer >= 0, not {min_anchors!r}")


def check_side(side) -> None:
    """Raise ValueError, naming the option, unless ``side`` is None, -1 or +1."""
    if side not in (None, -1, 1, -1.0, 1.0):
        raise ValueError(f"side must be null, -1 or +1, not {side!r}")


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
    """Levenberg-Marquardt on one frame: a problem (anchors, tags, options) set up once.

    The options and their defaults are `nrio.lsq.uls.solve_poses`' (documented there), which
    runs this solver's problem over a sequence. ``self.kernels`` is what runs it: the compiled
    `nrio.lsq.core`.
    """

    def __init__(
        self,
        anchors_w: np.ndarray,
        tags_b: np.ndarray,
        *,
        planar: bool = False,
        height: float | None = None,
        residual: str = "squared",
        robust: str | None = None,
        robust_scale: float = 0.1,
        max_dop: float = 100.0,
        max_residual: float = 1.0,
        min_anchors: int = 0,
        max_iters: int = 30,
        tol: float = 1e-8,
        step_tol: float = 1e-5,
        rotation: bool | None = None,
        side: float | None = None,
        mirror_threshold: float = MIRROR_THRESHOLD,
        mirror_tol: float = MIRROR_TOL,
    ):
        check_options(residual, robust, planar, height)
        check_min_anchors(min_anchors)
        check_side(side)
        self.rotation = rotation_observable(tags_b, planar) if rotation is None else rotation
        self.kernels = core
        self.setup = self.kernels.make_setup(
            anchors_w,
            tags_b,
            planar=planar,
            height=height,
            rotation=self.rotation,
            residual=residual,
            robust=robust,
            robust_scale=robust_scale,
            max_iters=max_iters,
            tol=tol,
            step_tol=step_tol,
            max_dop=max_dop,
            max_residual=max_residual,
            min_anchors=min_anchors,
            side=side,
            mirror_threshold=mirror_threshold,
            mirror_tol=mirror_tol,
        )
        self.anchors, self.tags = self.setup.anchors, self.setup.tags
        self.planar, self.height = planar, height
        self.dof = self.setup.dof
        self.mirrored = self.setup.mirrored  # coplanar anchors, 6-DoF: `solve_uls` tests both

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
