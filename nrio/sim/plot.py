"""Scene plot: a top view (anchors, hull or tunnel walls, obstacles, trajectories coloured by the
number of anchors measured) and, below, the anchor count and NLOS share over the first track
(over the last second where each step holds one range).

Uses matplotlib's object API on an Agg canvas: no pyplot state, no display needed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import BoundaryNorm
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from scipy.spatial import ConvexHull

from nrio.data.sequence import Sequence
from nrio.sim.scenes import Scene


def plot_scene(
    scene: Scene,
    tracks: list[tuple[Sequence, pd.DataFrame]],
    path: str | Path,
    title: str | None = None,
    anchors_w: np.ndarray | None = None,
) -> Path:
    """Draw a scene and some of its sequences to a PNG.

    Args:
        scene: the scene (true anchor positions are drawn).
        tracks: (sequence, its labels) pairs; positions are the ground truth at the steps.
        path: PNG file to write.
        anchors_w: [A, 3] true anchors to draw instead of the scene's (a flight's own layout).
    """
    path = Path(path)
    anchors_w = scene.anchors_w if anchors_w is None else np.asarray(anchors_w, float)
    span = np.ptp(np.concatenate([anchors_w[:, :2]] + [s.gt[:, :2] for s, _ in tracks]), axis=0)
    aspect = float(np.clip(span[1] / max(span[0], 1e-6), 0.15, 1.0))
    width = 13.0 if aspect < 0.5 else 9.0
    fig = Figure(figsize=(width, width * aspect * 0.75 + 3.2), layout="constrained")
    FigureCanvasAgg(fig)
    top, bottom = fig.subplots(2, 1, height_ratios=[max(aspect * 3.0, 1.2), 1.0])
    for wall in scene.walls:
        top.plot(wall[:, 0], wall[:, 1], color="0.3", lw=1.5)
    for poly, _height in scene.obstacles:
        top.add_patch(Polygon(poly, closed=True, color="0.6", alpha=0.7, lw=0))
    if scene.centreline is None and len(anchors_w) >= 3:
        hull = ConvexHull(anchors_w[:, :2])
        ring = anchors_w[np.append(hull.vertices, hull.vertices[0]), :2]
        top.plot(ring[:, 0], ring[:, 1], "--", color="tab:gray", lw=1, label="anchor hull")
    top.scatter(
        anchors_w[:, 0],
        anchors_w[:, 1],
        marker="^",
        s=50,
        c="tab:red",
        edgecolors="k",
        zorder=4,
        label=f"{len(anchors_w)} anchors",
    )
    # Colour by the anchor count where it varies (tunnel), else by inside / outside the hull.
    by_count = any(lab["num_anchors"].nunique() > 1 for _, lab in tracks)
    vmax = max(int(max((lab["num_anchors"].max() for _, lab in tracks), default=1)), 1)
    norm = BoundaryNorm(np.arange(-0.5, vmax + 1.5), 256)
    sc = None
    for k, (seq, lab) in enumerate(tracks):
        p = seq.gt_at_steps()
        if by_count:
            sc = top.scatter(
                p[:, 0], p[:, 1], c=lab["num_anchors"], cmap="viridis", norm=norm, s=4, zorder=3
            )
        else:
            inside = lab["inside_hull"].to_numpy()
            for sel, color, name in (
                (inside, "tab:green", "inside hull"),
                (~inside, "tab:purple", "outside hull"),
            ):
                top.scatter(
                    p[sel, 0],
                    p[sel, 1],
                    color=color,
                    s=4,
                    zorder=3,
                    label=name if k == 0 and sel.any() else None,
                )
        top.plot(p[0, 0], p[0, 1], "o", mfc="none", mec="k", ms=7, zorder=5)
    if sc is not None:
        fig.colorbar(sc, ax=top, label="anchors measured", ticks=range(vmax + 1), shrink=0.9)
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.legend(loc="upper left", fontsize=8)
    top.set_title(title or f"{scene.name}: {len(tracks)} sequence(s), o = start")
    if tracks:
        seq, lab = tracks[0]
        t = lab["t"].to_numpy()
        bottom.step(t, lab["num_anchors"], where="post", color="tab:blue", label="anchors measured")
        share = lab["num_nlos"] / lab["num_ranges"].clip(lower=1)
        if len(t) > 1 and lab["num_ranges"].max() <= 1:  # one range per step: share over 1 s
            window = max(1, int(round(1.0 / float(np.median(np.diff(t))))))
            share = lab["num_nlos"].rolling(window, min_periods=1).sum() / lab[
                "num_ranges"
            ].rolling(window, min_periods=1).sum().clip(lower=1)
        twin = bottom.twinx()
        twin.plot(t, share, color="tab:orange", lw=0.8, alpha=0.8, label="NLOS share")
        twin.set_ylim(0, 1)
        twin.set_ylabel("NLOS share of ranges")
        for col, color, name in (
            ("missing_window", "0.85", "anchor-loss window"),
            ("few_anchors", "0.6", "1-2 anchors left"),
        ):
            if not lab[col].any():
                continue
            bottom.fill_between(
                t,
                0,
                1,
                where=lab[col].to_numpy(),
                color=color,
                step="post",
                transform=bottom.get_xaxis_transform(),
                label=name,
                lw=0,
            )
        outside = ~lab["inside_hull"].to_numpy()
        if outside.any() and not outside.all():
            bottom.fill_between(
                t,
                0,
                0.05,
                where=outside,
                color="tab:red",
                step="post",
                transform=bottom.get_xaxis_transform(),
                label="outside hull",
                lw=0,
            )
        bottom.set_xlabel("t (s)")
        bottom.set_ylabel("anchors measured")
        bottom.set_title(f"{seq.name}")
        handles = bottom.get_legend_handles_labels()
        more = twin.get_legend_handles_labels()
        bottom.legend(
            handles[0] + more[0], handles[1] + more[1], loc="upper right", fontsize=8, ncols=5
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path
