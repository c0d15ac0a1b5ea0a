"""Random anchor layouts: each flight sets up its own anchors (``layouts`` block of a scene).

A scene with a ``layouts`` block has no fixed anchors: a kit of ``kit`` anchor devices
(``a00``, ``a01``, ...; each with its own pair biases, as antenna delays belong to a device) is
set up anew for a flight. A layout takes ``count`` devices of the kit at random and places them
uniformly in the xy box ``region`` at heights in ``height``, redrawn until

- every two anchors are at least ``min_spacing`` apart in xy,
- the xy convex hull covers at least ``min_area`` square metres,
- the heights span at least ``min_height_spread`` (so that the height is observable),
- no anchor stands within ``clearance`` of an obstacle's footprint.

Which flights share a layout is decided by `nrio.sim.generate.Simulator` (``test_layouts``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError

MAX_TRIES = 10_000  # draws per layout before the constraints are declared unsatisfiable


@dataclass
class LayoutParams:
    """The ``layouts`` block of a scene config (units m, m^2).

    Attributes:
        kit: anchor devices available (ids ``a00`` ... ``a{kit-1}``).
        count: (min, max) anchors per layout, both included.
        region: ``{low: [x, y], high: [x, y]}`` box of the anchors' xy.
        height: (min, max) anchor heights.
        min_spacing: smallest xy distance between two anchors.
        min_area: smallest area of the anchors' xy convex hull.
        min_height_spread: smallest max - min of the anchors' heights.
        clearance: smallest xy distance from an anchor to an obstacle's footprint.
        train: distinct layouts of the train flights, flight i flying layout ``i % train``;
            None: one per train flight.
    """

    kit: int
    count: tuple[int, int]
    region: dict
    height: tuple[float, float]
    min_spacing: float = 0.0
    min_area: float = 0.0
    min_height_spread: float = 0.0
    clearance: float = 0.0
    train: int | None = None

    def __post_init__(self) -> None:
        lo, hi = (int(c) for c in self.count)
        self.count = (lo, hi)
        if not 3 <= lo <= hi <= self.kit:
            raise ValueError(
                f"layouts.count {list(self.count)} must satisfy 3 <= min <= max <= kit ({self.kit})"
            )
        if self.train is not None and int(self.train) < 1:
            raise ValueError(f"layouts.train must be >= 1 or null, got {self.train}")

    @classmethod
    def from_dict(cls, d: dict) -> LayoutParams:
        d = dict(d)
        d.setdefault("kit", int(d["count"][1]))
        return cls(**d)


@dataclass
class Layout:
    """The anchors of one flight.

    Attributes:
        layout_id: name of the layout (flights that share it share the name).
        anchor_ids: [A] ids of the devices set up.
        columns: [A] their indices in the kit (columns of the installation's pair biases).
        anchors_w: [A, 3] true positions in W.
        anchors_surveyed_w: [A, 3] positions given to estimators (true + survey error).
    """

    layout_id: str
    anchor_ids: list[str]
    columns: np.ndarray
    anchors_w: np.ndarray
    anchors_surveyed_w: np.ndarray

    @property
    def num_anchors(self) -> int:
        return len(self.anchor_ids)


def kit_ids(kit: int) -> list[str]:
    """Ids of a kit's anchor devices: ``a00``, ``a01``, ..."""
    return [f"a{j:02d}" for j in range(kit)]


def distance_to_polygons(xy: np.ndarray, polygons: list[np.ndarray]) -> np.ndarray:
    """xy distance [N] from points [N, 2] to the nearest convex polygon (0 inside one).

    Polygons are [K, 2] corners in order (obstacle footprints); inf when there are none.
    """
    xy = np.atleast_2d(np.asarray(xy, float))
    out = np.full(len(xy), np.inf)
    for poly in polygons:
        a, b = poly, np.roll(poly, -1, axis=0)  # edges a -> b
        e = b - a  # [K, 2]
        w = xy[:, None, :] - a[None]  # [N, K, 2]
        u = np.clip(np.einsum("nki,ki->nk", w, e) / np.einsum("ki,ki->k", e, e), 0.0, 1.0)
        d = np.linalg.norm(w - u[..., None] * e[None], axis=-1).min(axis=1)
        cross = e[None, :, 0] * w[..., 1] - e[None, :, 1] * w[..., 0]  # [N, K]
        inside = (cross >= 0).all(axis=1) | (cross <= 0).all(axis=1)
        out = np.minimum(out, np.where(inside, 0.0, d))
    return out


def hull_area(xy: np.ndarray) -> float:
    """Area (m^2) of the convex hull of points [N, 2] (0 when they span no area)."""
    if len(xy) < 3:
        return 0.0
    try:
        return float(ConvexHull(xy).volume)  # in 2-D the "volume" is the area
    except QhullError:
        return 0.0


def draw_layout(
    params: LayoutParams,
    layout_id: str,
    rng: np.random.Generator,
    survey_sigma: float = 0.0,
    obstacles: list[np.ndarray] | None = None,
) -> Layout:
    """A random layout satisfying the constraints of ``params`` (see the module docstring).

    Args:
        layout_id: its name.
        rng: the layout's own random stream.
        survey_sigma: std (m) of the surveyed positions' error per axis.
        obstacles: footprints [K, 2] the anchors keep ``params.clearance`` from.

    Raises:
        ValueError: no draw of ``MAX_TRIES`` met the constraints.
    """
    low = np.asarray(params.region["low"], float)
    high = np.asarray(params.region["high"], float)
    polys = list(obstacles or [])
    lo, hi = params.count
    n = int(rng.integers(lo, hi + 1))
    for _ in range(MAX_TRIES):
        xy = rng.uniform(low, high, (n, 2))
        z = rng.uniform(*params.height, n)
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1)[np.triu_indices(n, 1)]
        if gaps.min() < params.min_spacing or np.ptp(z) < params.min_height_spread:
            continue
        if polys and (distance_to_polygons(xy, polys) < params.clearance).any():
            continue
        if hull_area(xy) < params.min_area:
            continue
        break
    else:
        raise ValueError(
            f"no layout of {n} anchors met the constraints of `layouts` in {MAX_TRIES} draws: "
            "lower min_spacing / min_area / min_height_spread or widen the region"
        )
    columns = np.sort(rng.choice(params.kit, n, replace=False))
    anchors = np.concatenate([xy, z[:, None]], axis=1)
    surveyed = anchors + rng.normal(0.0, 1.0, anchors.shape) * survey_sigma
    ids = kit_ids(params.kit)
    return Layout(layout_id, [ids[c] for c in columns], columns, anchors, surveyed)
