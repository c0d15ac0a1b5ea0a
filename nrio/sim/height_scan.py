"""How well one frame's ranges fix the height: ``python -m nrio.sim.height_scan scene=tunnel``.

Hydra overrides as for `nrio.sim.report` (``scene=...``, ``seed=...``, ``+split=val``,
``+root=DIR``). At the true x, y and attitude of every frame with at least ``min_ranges``
ranges, the Huber cost of the ranges is scanned over the height (offsets from the true one,
`height_scan`), and its minimum is compared with the truth and with the mirror height through
the anchors' mean plane. Four cases hand an estimator more and more of what it cannot know:

- ``surveyed, mean-calib``: the surveyed anchors, the ranges corrected by the per-pair mean
  error fitted on the train split (what ULS-calib and ``range_bias=mean`` have);
- ``true anchors, mean-calib``: the anchors where they truly are;
- ``true anchors and pair biases``: also the installation's true pair biases removed;
- ``... no NLOS or multipath``: also every NLOS or multipath range dropped (Gaussian noise only).

Rows are per band of the true height's distance from the anchors' mean plane. Where the anchors
are about coplanar (the tunnel's, at 2.2 ± 0.1 m) a range changes with the height only to second
order near the plane, so a frame's ranges see the height poorly and cannot tell it from its
mirror; the causal bound of `nrio.sim.report` (``filter_z``) is what accumulating them with an
IMU could reach with no NLOS, no multipath and the anchors known.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from nrio.data.folder import read_split
from nrio.geometry.poses import tag_positions_w
from nrio.lsq.bias import PairBias
from nrio.sim.generate import Simulator, ensure_dataset, load_scene_config
from nrio.sim.labels import read_range_labels, read_splits
from nrio.sim.report import sim_config

OFFSETS = np.round(np.arange(-1.6, 1.6001, 0.05), 6)  # m, heights scanned around the truth
BANDS = ((0.0, 0.2), (0.2, 0.4), (0.4, 0.7), (0.7, np.inf))  # m from the anchors' plane
NEAR = 0.2  # m: a minimum this close to the truth (the mirror) counts as found (mirrored)


def height_scan(
    ranges: np.ndarray,
    mask: np.ndarray,
    anchors_w: np.ndarray,
    tags_b: np.ndarray,
    poses: np.ndarray,
    offsets: np.ndarray = OFFSETS,
    huber: float = 0.1,
    min_ranges: int = 12,
) -> np.ndarray:
    """[T] the height offset (m, from ``offsets``) that minimises each frame's Huber cost of
    its ranges, the body at ``poses`` [T, 7] (x y z qx qy qz qw) raised by the offset; NaN for
    frames with fewer than ``min_ranges`` ranges.

    Args:
        ranges, mask: [T, M, A] ranges and where they were measured.
        anchors_w: [A, 3]; tags_b: [M, 3] lever arms.
    """
    T = len(poses)
    out = np.full(T, np.nan)
    count = mask.reshape(T, -1).sum(1)
    for k in np.flatnonzero(count >= min_ranges):
        scan = np.repeat(poses[k : k + 1], len(offsets), axis=0)
        scan[:, 2] += offsets
        q = tag_positions_w(scan, tags_b)  # [Z, M, 3]
        pred = np.linalg.norm(q[:, :, None] - anchors_w[None, None], axis=-1)  # [Z, M, A]
        r = np.abs(ranges[k][None] - pred)[:, mask[k]]
        cost = np.where(r < huber, 0.5 * r**2, huber * (r - 0.5 * huber)).sum(1)
        out[k] = offsets[int(np.argmin(cost))]
    return out


def _flags(seq, root: Path) -> np.ndarray:
    """[T, M, A] True where the range was NLOS or multipath (the simulator's range labels)."""
    rl = read_range_labels(root / seq.name)
    flags = np.zeros(seq.mask.shape, dtype=bool)
    k = np.searchsorted(seq.t, rl["t"].to_numpy() - 1e-6)
    tags = {t: i for i, t in enumerate(seq.tag_ids)}
    anchors = {a: i for i, a in enumerate(seq.anchor_ids)}
    i = rl["tag_id"].map(tags).to_numpy()
    j = rl["anchor_id"].map(anchors).to_numpy()
    flags[k, i, j] = (rl["nlos"] | rl["multipath"]).to_numpy()
    return flags


def height_report(
    scene, seed: int = 0, root: str | Path | None = None, split: str = "test", **scan_kw
) -> list[dict]:
    """Rows (case, band of |true z - anchors' mean z|, frames, RMS of the minimum's offset
    from the truth, share within `NEAR` of the truth, of the mirror) for the frames of
    ``split`` of a simulated dataset."""
    cfg = load_scene_config(scene)
    root = Path(ensure_dataset(cfg, root=root, seed=seed))
    sim = Simulator(cfg, seed)
    names = read_splits(root)
    seqs = read_split(root, names[split])
    bias = PairBias("mean").fit(read_split(root, names["train"]))
    found: dict[str, list] = {}
    heights = []
    for seq in seqs:
        layout = sim.layout_of(seq.name)  # the flight's true anchors
        true_anchors = layout.anchors_w
        plane = float(np.mean(true_anchors[:, 2]))
        poses = seq.gt_at_steps()
        heights.append(poses[:, 2] - plane)
        pair_bias = sim.pair_bias[:, layout.columns]
        unbiased = np.where(seq.mask, seq.ranges - pair_bias[None], 0.0)
        flags = _flags(seq, root)
        calibrated = bias.correct(seq)
        cases = {
            "surveyed, mean-calib": (calibrated, seq.mask, seq.anchors_w),
            "true anchors, mean-calib": (calibrated, seq.mask, true_anchors),
            "true anchors and pair biases": (unbiased, seq.mask, true_anchors),
            "... no NLOS or multipath": (unbiased, seq.mask & ~flags, true_anchors),
        }
        for case, (ranges, mask, anchors) in cases.items():
            best = height_scan(ranges, mask, anchors, seq.tags_b, poses, **scan_kw)
            found.setdefault(case, []).append(best)
    dz = np.concatenate(heights)
    mirror = -2.0 * dz  # the mirror height's offset from the truth
    rows = []
    for case, parts in found.items():
        best = np.concatenate(parts)
        ok = np.isfinite(best)
        for lo, hi in BANDS:
            sel = ok & (np.abs(dz) >= lo) & (np.abs(dz) < hi)
            if not sel.any():
                continue
            rows.append(
                {
                    "case": case,
                    "|z - plane|": f"{lo:.1f}-{hi:.1f}" if np.isfinite(hi) else f">{lo:.1f}",
                    "frames": int(sel.sum()),
                    "rms": float(np.sqrt(np.mean(best[sel] ** 2))),
                    "near_truth": float(np.mean(np.abs(best[sel]) < NEAR)),
                    "near_mirror": float(np.mean(np.abs(best[sel] - mirror[sel]) < NEAR)),
                }
            )
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    cfg = sim_config(argv)
    rows = height_report(
        cfg.scene, seed=int(cfg.seed), root=cfg.get("root"), split=str(cfg.get("split", "test"))
    )
    print(pd.DataFrame(rows).to_string(index=False, float_format=lambda x: f"{x:.2f}"))
    return rows


if __name__ == "__main__":
    main()
