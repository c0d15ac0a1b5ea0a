"""The nominal frame N: origin at the centroid of the anchors in range, axes from their PCA.

The paper defines N per time step from the anchors nearby, so that network inputs stay small
and scene-independent. PCA axes are ambiguous (signs; order when two spreads are close) and
degenerate for colinear or single anchors, so N is made deterministic and continuous:

- coplanar or 3-D anchor sets: e1 = the principal axis, e3 = the normal of the best-fit plane;
- colinear sets (second spread < ``eps``): e1 along the line, e3 = W's up orthogonalised
  against it (x_W if the line is vertical);
- a single anchor (or coincident ones): the axes of the previous frame (W's axes at the start);
- no anchor in range: the whole previous frame is carried.
Of the candidate axis choices left (signs, and a quarter turn about e3 when the two largest
spreads are within ``order_tol`` of each other) the one closest to the previous frame is taken,
so N never flips as anchors enter and leave; the first frame has e3 up and e1 toward +x_W.
Frames are computed once per run of steps with the same anchor set (no loop over steps).
"""

from __future__ import annotations

import numpy as np
from torch import Tensor

_X, _Z = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])


def _pca_axes(points: np.ndarray, eps: float) -> tuple[np.ndarray | None, np.ndarray]:
    """Axes [3, 3] (columns e1 e2 e3, right-handed) and spreads of a point set (None if a point)."""
    d = points - points.mean(0)
    evals, evecs = np.linalg.eigh(d.T @ d / len(points))
    spreads = np.sqrt(np.clip(evals[::-1], 0, None))
    evecs = evecs[:, ::-1]
    if spreads[0] < eps:
        return None, spreads
    e1 = evecs[:, 0]
    if spreads[1] < eps:  # colinear: complete with gravity
        up = _Z if abs(e1 @ _Z) < 0.99 else _X
        e3 = up - (up @ e1) * e1
        e3 /= np.linalg.norm(e3)
    else:
        e3 = evecs[:, 2]
    return np.stack([e1, np.cross(e3, e1), e3], axis=1), spreads


def _candidates(R: np.ndarray, swap: bool) -> list[np.ndarray]:
    e1, e2, e3 = R.T
    out = [R, np.stack([-e1, -e2, e3], 1), np.stack([e1, -e2, -e3], 1), np.stack([-e1, e2, -e3], 1)]
    if swap:  # quarter turns about e3 (and their flips)
        out += [np.stack([e2, -e1, e3], 1), np.stack([-e2, e1, e3], 1)]
        out += [np.stack([e2, e1, -e3], 1), np.stack([-e2, -e1, -e3], 1)]
    return out


def _initial_choice(cands: list[np.ndarray]) -> np.ndarray:
    """First frame: e3 up (ties: +x), then e1 toward +x_W (ties: +y)."""

    def key(R):
        e1, _, e3 = R.T
        return (
            round(float(e3 @ _Z), 9),
            round(float(e3[0]), 9),
            round(float(e1[0]), 9),
            float(e1[1]),
        )

    return max(cands, key=key)


def principal_axes(
    points: np.ndarray, eps: float = 0.05
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroid [3], axes R [3, 3] (columns; the first-frame convention: e3 up, e1 toward +x_W)
    and spreads [3] (decreasing) of a point set; W's axes when the points coincide."""
    points = np.asarray(points, dtype=np.float64)
    axes, spreads = _pca_axes(points, eps)
    R = np.eye(3) if axes is None else _initial_choice(_candidates(axes, swap=False))
    return points.mean(0), R, spreads


FLAT = 0.1  # anchors are coplanar when their spread along the normal is below FLAT x the second


def anchor_plane(anchors_w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """The anchors' principal frame (centre [3], axes [3,3], spreads [3]) and whether they are
    coplanar: spread along the normal (third axis, pointing up) below `FLAT` x the second
    spread, e.g. anchors at about one height along a tunnel's walls, or any three anchors."""
    center, R, spread = principal_axes(anchors_w)
    return center, R, spread, bool(spread[2] < FLAT * spread[1])


class NominalFrameTracker:
    """The nominal frame step by step (streaming): ``update(in_range)`` -> (center, R).

    The one implementation of the rules above; `nominal_frames` runs it once per run of steps
    with the same anchor set.
    """

    def __init__(self, anchors_w: np.ndarray, eps: float = 0.05, order_tol: float = 0.1):
        self.anchors_w = np.asarray(anchors_w, dtype=np.float64)
        self.eps, self.order_tol = eps, order_tol
        self.center = self.anchors_w.mean(0) if len(self.anchors_w) else np.zeros(3)
        self.R: np.ndarray | None = None
        self._last: np.ndarray | None = None

    def update(self, in_range: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        in_range = np.asarray(in_range, dtype=bool)
        if self._last is not None and np.array_equal(in_range, self._last):
            return self.center, self.R
        self._last = in_range.copy()
        pts = self.anchors_w[in_range]
        R_prev = self.R
        if len(pts) == 0:
            c, R = self.center, (np.eye(3) if R_prev is None else R_prev)
        else:
            c = pts.mean(0)
            axes, spreads = _pca_axes(pts, self.eps)
            if axes is None:
                R = np.eye(3) if R_prev is None else R_prev
            else:
                swap = (
                    spreads[1] >= self.eps
                    and (spreads[0] - spreads[1]) < self.order_tol * spreads[0]
                )
                cands = _candidates(axes, swap)
                if R_prev is None:
                    R = _initial_choice(cands)
                else:
                    R = max(cands, key=lambda Q: float(np.trace(R_prev.T @ Q)))
        self.center, self.R = c, R
        return c, R


def nominal_frames(
    anchors_w: np.ndarray, in_range: np.ndarray, eps: float = 0.05, order_tol: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """Nominal frames of a sequence.

    Args:
        anchors_w: [A, 3] anchor positions in W.
        in_range: [T, A] which anchors are measured at each step (by any tag).
        eps: spread (m) below which a direction counts as degenerate.
        order_tol: relative difference of the two largest spreads below which their order is
            ambiguous (and resolved by continuity).

    Returns:
        center [T, 3] (t_N^W) and R [T, 3, 3] (R_N^W; columns are N's axes in W).
    """
    in_range = np.asarray(in_range, dtype=bool)
    T = len(in_range)
    center = np.zeros((T, 3))
    rot = np.zeros((T, 3, 3))
    if T == 0:
        return center, rot
    change = np.flatnonzero(np.any(in_range[1:] != in_range[:-1], axis=1)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [T]])
    tracker = NominalFrameTracker(anchors_w, eps, order_tol)
    for s, e in zip(starts, ends, strict=True):
        center[s:e], rot[s:e] = tracker.update(in_range[s])
    return center, rot


# ------------------------------------------------------------------ transforms (torch)
def points_w_to_n(p_w: Tensor, center: Tensor, R: Tensor) -> Tensor:
    """p^N = R^T (p^W - c) for points [..., 3] with frames center [..., 3], R [..., 3, 3]."""
    return ((p_w - center).unsqueeze(-2) @ R).squeeze(-2)


def points_n_to_w(p_n: Tensor, center: Tensor, R: Tensor) -> Tensor:
    """p^W = R p^N + c."""
    return (R @ p_n.unsqueeze(-1)).squeeze(-1) + center


def vectors_w_to_n(v_w: Tensor, R: Tensor) -> Tensor:
    """Free vectors (deltas, velocities) rotate only: v^N = R^T v^W."""
    return (v_w.unsqueeze(-2) @ R).squeeze(-2)


def vectors_n_to_w(v_n: Tensor, R: Tensor) -> Tensor:
    return (R @ v_n.unsqueeze(-1)).squeeze(-1)


def rotations_w_to_n(R_wb: Tensor, R: Tensor) -> Tensor:
    """Body orientation in N: R_B^N = (R_N^W)^T R_B^W."""
    return R.transpose(-1, -2) @ R_wb


def rotations_n_to_w(R_nb: Tensor, R: Tensor) -> Tensor:
    return R @ R_nb
