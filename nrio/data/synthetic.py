"""Tiny synthetic sequences with exact geometry, for tests, examples and smoke runs."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from nrio.data.sequence import Meta, Sequence
from nrio.geometry.poses import interpolate_poses, tag_positions_w, yaw_to_quat

ANCHORS_BOX = np.array(
    [[-4, -3, 0.2], [4, -3, 2.5], [4, 3, 0.3], [-4, 3, 2.4], [0, -3.5, 1.2], [0, 3.5, 1.8]],
    dtype=float,
)
TAGS = np.array([[0.2, 0.0, 0.0], [-0.1, 0.2, 0.05], [-0.1, -0.2, 0.1]])


def make_sequence(
    T: int = 50,
    planar: bool = False,
    noise: float = 0.0,
    seed: int = 0,
    anchors: np.ndarray | None = None,
    tags: np.ndarray | None = None,
    height: float = 1.0,
    with_imu: bool = False,
    name: str = "synthetic",
) -> Sequence:
    """A circle-ish trajectory inside the anchors with exact (or Gaussian-noisy) ranges."""
    rng = np.random.default_rng(seed)
    anchors = ANCHORS_BOX if anchors is None else anchors
    tags = TAGS if tags is None else tags
    t = np.arange(T) * 0.1
    x, y = 1.5 * np.cos(0.3 * t), 1.0 * np.sin(0.3 * t)
    yaw = 0.3 * t + 0.5
    if planar:
        z = np.full(T, height)
        q = yaw_to_quat(yaw)
    else:
        z = height + 0.3 * np.sin(0.5 * t)
        q = Rotation.from_euler(
            "zyx", np.stack([yaw, 0.1 * np.sin(t), 0.05 * np.cos(t)], 1)
        ).as_quat()
    gt = np.concatenate([np.stack([x, y, z], 1), q], axis=1)
    qw = tag_positions_w(gt, tags)
    ranges = np.linalg.norm(qw[:, :, None] - anchors[None, None], axis=-1)
    ranges = ranges + noise * rng.standard_normal(ranges.shape)
    mask = np.ones(ranges.shape, dtype=bool)
    kw = {}
    if with_imu:
        kw["imu_t"] = np.arange(T * 20) * 0.005
        kw["imu"] = rng.standard_normal((T * 20, 6))
    return Sequence(
        name,
        [f"a{j}" for j in range(len(anchors))],
        anchors,
        [f"t{i}" for i in range(len(tags))],
        tags,
        t,
        ranges,
        mask,
        gt_t=t,
        gt=gt,
        meta=Meta(planar=planar, height=height if planar else None),
        **kw,
    )


def write_tiny_dataset(
    root, T: int = 120, names: tuple[str, str, str] = ("a", "b", "c"), **kw
) -> list[str]:
    """Write three short synthetic sequences (train, val, test) in the generic format.

    Returns the `nrio-train` / `nrio-eval` overrides that use them (``data=folder
    data.root=ROOT data.train=[a] data.val=[b] data.test=[c]``): a dataset for smoke runs and
    tests. ``kw`` goes to `make_sequence` (default: planar, 2 cm range noise).
    """
    from pathlib import Path

    from nrio.data.folder import write_sequence

    root = Path(root)
    kw = {"planar": True, "noise": 0.02, **kw}
    for i, name in enumerate(names):
        write_sequence(make_sequence(T=T, seed=i, name=name, **kw), root / name)
    return tiny_dataset_overrides(root, names)


def tiny_dataset_overrides(root, names: tuple[str, str, str] = ("a", "b", "c")) -> list[str]:
    """The overrides of `write_tiny_dataset`'s sequences under ``root``."""
    train, val, test = names
    return [
        "data=folder",
        f"data.root={root}",
        f"data.train=[{train}]",
        f"data.val=[{val}]",
        f"data.test=[{test}]",
    ]


def round_robin(seq: Sequence, per_anchor_hz: float = 10.0) -> Sequence:
    """``seq``'s motion as a radio that ranges one anchor at a time would measure it: anchors
    in turn, ``per_anchor_hz`` ranges a second each, every range exact at its own time (one
    range per step; all tags of a poll at once). IMU and ground truth are kept."""
    A = seq.num_anchors
    t = np.arange(seq.t[0], seq.t[-1], 1.0 / (per_anchor_hz * A))
    tags_w = tag_positions_w(interpolate_poses(seq.gt_t, seq.gt, t), seq.tags_b)  # [T, M, 3]
    j = np.arange(len(t)) % A
    k = np.arange(len(t))
    ranges = np.zeros((len(t), seq.num_tags, A))
    mask = np.zeros(ranges.shape, dtype=bool)
    ranges[k, :, j] = np.linalg.norm(tags_w - seq.anchors_w[j][:, None], axis=-1)
    mask[k, :, j] = True
    return dataclasses.replace(seq, t=t, ranges=ranges, mask=mask)
