"""Scene config -> simulated sequences -> a dataset directory (generic format plus labels).

Randomness: the installation (anchor height jitter, survey errors, per-pair biases) comes from
``SeedSequence(seed, spawn_key=(0,))`` and is shared by all splits, as real hardware is; sequence
``i`` of split ``s`` uses ``spawn_key=(1 + s, i)`` (``s`` indexes ``ALL_SPLITS``), so train,
val and test never share a trajectory and a sequence does not change when the number of
sequences does. Scenes with a ``layouts`` block draw anchor layouts from streams of their own:
layout ``l`` of the train flights from ``spawn_key=(LAYOUT_KEY, 0, l)``, and (``test_layouts:
unseen``) the layout of flight ``i`` of val / test from ``(LAYOUT_KEY, 1, i)`` / ``(LAYOUT_KEY,
2, i)``, streams the train flights never use.

Caching: `generate_dataset` writes into ``root/<hash>`` where the hash covers the resolved scene
config, the seed and `SIM_VERSION`; `ensure_dataset` does so under ``$NRIO_CACHE_DIR/sim``
(default ``~/.cache/nrio/sim``). A dataset is written into a temporary sibling directory and
renamed into place once complete, so an interrupted run never leaves a half dataset behind.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import pandas as pd
import yaml
from omegaconf import DictConfig, OmegaConf

from nrio.config import config_dir
from nrio.data.folder import write_sequence
from nrio.data.sequence import Meta, Sequence
from nrio.geometry.poses import tag_positions_w
from nrio.sim.imu import ImuParams, imu_times, simulate_imu
from nrio.sim.labels import write_table
from nrio.sim.layouts import Layout, LayoutParams, draw_layout
from nrio.sim.scenes import Scene, build_scene, inside_hull
from nrio.sim.trajectory import Motion
from nrio.sim.uwb import (
    RangeSimulation,
    UwbParams,
    outage_windows,
    poll_schedule,
    random_outages,
    sample_pair_bias,
    simulate_ranges,
)

log = logging.getLogger("nrio.sim")

SIM_VERSION = 1  # bump when a change alters generated data: it is part of the cache key
SPLITS = ("train", "val", "test")  # every scene has these
# Optional splits: ``test_seen`` flies the train flights' anchor layouts (with ``test_layouts:
# unseen``, the test split holds the flights over layouts never seen in training).
EXTRA_SPLITS = ("test_seen",)
ALL_SPLITS = SPLITS + EXTRA_SPLITS
ANCHOR_LOSS = ("none", "random", "windows")
TEST_LAYOUTS = ("same", "unseen")
LAYOUT_KEY = 10  # first spawn key of the anchor-layout streams
# Written precision: far below every noise level, and it keeps the CSVs short.
DECIMALS = {"ranges": 4, "imu": 7, "position": 6, "quat": 9}


def load_scene_config(scene: str | Mapping | DictConfig, overrides: Mapping | None = None) -> dict:
    """A scene config as a plain dict: a name (conf/scene/<name>.yaml) or a config mapping.

    Args:
        scene: scene name or config.
        overrides: nested mapping merged over it (e.g. ``{"splits": {"train": {"count": 1}}}``).
    """
    if isinstance(scene, str):
        path = Path(config_dir()) / "scene" / f"{scene}.yaml"
        if not path.is_file():
            known = sorted(p.stem for p in path.parent.glob("*.yaml"))
            raise FileNotFoundError(f"no scene {scene!r} (known: {known})")
        cfg = OmegaConf.load(path)
    else:
        cfg = OmegaConf.create(scene if isinstance(scene, DictConfig) else dict(scene))
    if overrides:
        cfg = OmegaConf.merge(cfg, OmegaConf.create(dict(overrides)))
    return OmegaConf.to_container(cfg, resolve=True)


def split_names(scene: str | Mapping, split: str) -> list[str]:
    """Names of a split's sequences (``train_000``, ...), known without generating anything."""
    cfg = load_scene_config(scene) if isinstance(scene, str) else scene
    if split not in cfg["splits"]:
        raise ValueError(
            f"scene {cfg.get('name')!r} has no split {split!r} (it has {list(cfg['splits'])})"
        )
    return [f"{split}_{i:03d}" for i in range(int(cfg["splits"][split]["count"]))]


def parse_name(name: str) -> tuple[str, int]:
    """(split, index) of a sequence name: ``test_seen_003`` -> (``test_seen``, 3)."""
    split, _, index = str(name).rpartition("_")
    if split not in ALL_SPLITS or not index.isdigit():
        raise ValueError(f"{name!r} is not a simulated sequence name (<split>_<index>)")
    return split, int(index)


def config_hash(scene_cfg: Mapping, seed: int) -> str:
    """Key of a dataset: the resolved scene config, the seed and the simulator version."""
    blob = json.dumps(
        {"scene": scene_cfg, "seed": int(seed), "version": SIM_VERSION}, sort_keys=True, default=str
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=tuple(key)))


@dataclass
class SimSequence:
    """A simulated sequence with everything the files do not hold in the generic format."""

    sequence: Sequence
    labels: pd.DataFrame  # per step, see nrio.sim.labels
    ranges: RangeSimulation
    imu_bias: np.ndarray  # [N, 6]
    motion: Motion


class Simulator:
    """One installation of a scene (fixed by the seed) that produces its sequences.

    Args:
        scene_cfg: scene name or config (see conf/scene/*.yaml).
        seed: dataset seed.
    """

    def __init__(self, scene_cfg: str | Mapping, seed: int = 0):
        self.cfg = load_scene_config(scene_cfg)
        self.seed = int(seed)
        self.hash = config_hash(self.cfg, self.seed)
        hw = _rng(self.seed, 0)
        self.scene: Scene = build_scene(self.cfg, hw)
        self.uwb = UwbParams.from_dict(self.cfg["uwb"])
        self.imu = ImuParams(**self.cfg["imu"])
        self.layouts = self._layout_params()
        self.test_layouts = self.cfg.get("test_layouts", "same")
        if self.test_layouts not in TEST_LAYOUTS:
            raise ValueError(f"test_layouts: {self.test_layouts!r} not in {TEST_LAYOUTS}")
        if self.test_layouts == "unseen" and self.layouts is None:
            raise ValueError(
                "test_layouts: unseen draws a layout per val/test flight: "
                "the scene needs a `layouts` block"
            )
        kit = self.layouts.kit if self.layouts is not None else self.scene.num_anchors
        self.pair_bias = sample_pair_bias(self.uwb, len(self.scene.tag_ids), kit, hw)
        self._layout_cache: dict[tuple[int, int], Layout] = {}
        unknown = [s for s in self.cfg["splits"] if s not in ALL_SPLITS]
        if unknown:
            raise ValueError(f"splits: unknown split(s) {unknown}; known: {list(ALL_SPLITS)}")
        for split in self.names():
            loss = self.cfg["splits"][split].get("anchor_loss", "none")
            if loss not in ANCHOR_LOSS:
                raise ValueError(f"splits.{split}.anchor_loss: {loss!r} not in {ANCHOR_LOSS}")
            if loss != "none" and loss not in (self.cfg.get("anchor_loss") or {}):
                raise ValueError(
                    f"splits.{split}.anchor_loss is {loss!r}: anchor_loss.{loss} "
                    "is missing from the scene config"
                )

    def _layout_params(self) -> LayoutParams | None:
        block = self.cfg.get("layouts")
        if block is None:
            return None
        kind = self.cfg["geometry"]["kind"]
        if kind not in ("room", "field"):
            raise ValueError(
                f"layouts: random anchor layouts need a room or field geometry, not {kind!r}"
            )
        if self.scene.num_anchors:
            raise ValueError("geometry.anchors must be empty when a `layouts` block draws them")
        return LayoutParams.from_dict(block)

    def names(self) -> dict[str, list[str]]:
        """Sequence names per split: ``train_000``, ``val_000``, ``test_000``, ... (and the
        optional splits the scene has, e.g. ``test_seen_000``)."""
        return {
            s: split_names(self.cfg, s)
            for s in ALL_SPLITS
            if s in SPLITS or s in self.cfg["splits"]
        }

    # ------------------------------------------------------------------- layouts
    def layout_seen(self, split: str) -> bool:
        """Whether the flights of ``split`` fly layouts of the train flights."""
        return not (self.test_layouts == "unseen" and split in ("val", "test"))

    def layout(self, split: str, index: int) -> Layout:
        """The anchors of flight ``index`` of ``split``.

        Without a ``layouts`` block: the installation's anchors for every flight. With one:
        train flight i flies train layout ``i % layouts.train`` (default: its own), and so do
        flight i of ``test_seen`` and, with ``test_layouts: same``, of val and test; with
        ``test_layouts: unseen`` each val and test flight has a layout of its own.
        """
        if self.layouts is None:
            sc = self.scene
            return Layout(
                "installation",
                list(sc.anchor_ids),
                np.arange(sc.num_anchors),
                sc.anchors_w,
                sc.anchors_surveyed_w,
            )
        if not self.layout_seen(split):
            return self._drawn(1 + ("val", "test").index(split), index, f"{split}_layout")
        pool = self.layouts.train or int(self.cfg["splits"]["train"]["count"])
        if pool < 1:
            raise ValueError("flights over the train layouts need at least one train flight")
        return self._drawn(0, index % pool, "train_layout")

    def layout_of(self, name: str) -> Layout:
        """The layout of a sequence by name (``test_seen_003``)."""
        return self.layout(*parse_name(name))

    def _drawn(self, stream: int, index: int, prefix: str) -> Layout:
        key = (stream, index)
        if key not in self._layout_cache:
            self._layout_cache[key] = draw_layout(
                self.layouts,
                f"{prefix}_{index:03d}",
                _rng(self.seed, LAYOUT_KEY, stream, index),
                float(self.cfg["geometry"].get("anchor_survey_sigma", 0.0)),
                [poly for poly, _height in self.scene.obstacles],
            )
        return self._layout_cache[key]

    # ----------------------------------------------------------------- sequences
    def sequence(self, split: str, index: int) -> SimSequence:
        """Simulate sequence ``index`` of ``split``."""
        names = self.names()
        if split not in names:
            raise ValueError(f"unknown split {split!r}; choose one of {tuple(names)}")
        spec = self.cfg["splits"][split]
        duration = float(spec["duration"])
        rng = _rng(self.seed, 1 + ALL_SPLITS.index(split), index)
        sc = self.scene
        lay = self.layout(split, index)
        anchors = lay.anchors_w
        M, A = len(sc.tag_ids), lay.num_anchors
        motion = sc.make_motion(rng, duration)
        imu_t = imu_times(duration, self.imu.rate)
        imu, bias = simulate_imu(motion, imu_t, self.imu, rng)
        round_robin = self.uwb.schedule == "round_robin"
        if round_robin:
            t, polled = poll_schedule(duration, M, A, self.uwb, rng)
            uwb = replace(self.uwb, rate=self.uwb.poll_rate)  # time steps of the channel
        else:
            t, uwb = imu_times(duration, self.uwb.rate), self.uwb
        poses = motion.poses(t)
        dist_body = np.linalg.norm(poses[:, None, :3] - anchors[None], axis=-1)  # [T, A]
        available, missing, few = self._anchor_loss(
            spec.get("anchor_loss", "none"), t, dist_body, uwb.rate, rng
        )
        rs = simulate_ranges(
            tag_positions_w(poses, sc.tags_b),
            anchors,
            uwb,
            self.pair_bias[:, lay.columns],
            rng,
            sc.blockers,
            available,
        )
        valid = rs.mask
        if round_robin:
            dropped = rng.random(len(t)) < self.uwb.poll_drop
            valid = valid & polled & ~dropped[:, None, None]
            num_anchors = _anchors_in_last_round(valid, M * A)
            keep = valid.any(axis=(1, 2))  # an exchange without a range is no step
            t, poses, dist_body = t[keep], poses[keep], dist_body[keep]
            missing, few, num_anchors, valid = (
                missing[keep],
                few[keep],
                num_anchors[keep],
                valid[keep],
            )
            rs = RangeSimulation(**{f.name: getattr(rs, f.name)[keep] for f in fields(rs)})
            rs.mask, rs.ranges = valid, np.where(valid, rs.ranges, 0.0)
        else:
            num_anchors = valid.any(axis=1).sum(axis=1)
        labels = pd.DataFrame(
            {
                "t": t,
                "inside_hull": inside_hull(
                    poses[:, :2], anchors[:, :2], dist_body <= self.uwb.max_range
                ),
                "missing_window": missing,
                "few_anchors": few,
                "num_anchors": num_anchors,
                "num_ranges": valid.sum(axis=(1, 2)),
                "num_nlos": (valid & rs.nlos).sum(axis=(1, 2)),
                "num_multipath": (valid & rs.multipath).sum(axis=(1, 2)),
            }
        )
        gt = motion.poses(imu_t)
        gt = np.concatenate(
            [gt[:, :3].round(DECIMALS["position"]), gt[:, 3:].round(DECIMALS["quat"])], axis=1
        )
        name = f"{split}_{index:03d}"
        info = {
            "scene": sc.name,
            "split": split,
            "index": int(index),
            "seed": self.seed,
            "hash": self.hash,
            "version": SIM_VERSION,
            "gravity": float(self.imu.gravity),
        }
        if self.layouts is not None:
            info["layout"] = "seen" if self.layout_seen(split) else "unseen"
            info["layout_id"] = lay.layout_id
        meta = Meta(planar=sc.planar, height=sc.height, body_side=sc.body_side, extra={"sim": info})
        seq = Sequence(
            name,
            lay.anchor_ids,
            lay.anchors_surveyed_w.round(DECIMALS["position"]),
            sc.tag_ids,
            sc.tags_b,
            t,
            rs.ranges.round(DECIMALS["ranges"]),
            valid,
            imu_t=imu_t,
            imu=imu.round(DECIMALS["imu"]),
            gt_t=imu_t,
            gt=gt,
            meta=meta,
        )
        return SimSequence(seq, labels, rs, bias, motion)

    def _anchor_loss(self, kind: str, t, dist_body, rate: float, rng):
        T, A = dist_body.shape
        none = np.zeros(T, dtype=bool)
        if kind == "none":
            return np.ones((T, A), dtype=bool), none, none
        cfg = self.cfg["anchor_loss"][kind]
        if kind == "random":
            avail = random_outages(T, A, rate, cfg["fraction"], cfg["mean_duration"], rng)
            return avail, none, none
        w = outage_windows(
            t,
            dist_body,
            self.uwb.max_range,
            cfg["count"],
            cfg["duration"],
            cfg["fraction"],
            cfg["margin"],
            cfg["few"]["duration"],
            list(cfg["few"]["keep"]),
            rng,
        )
        return w.available, w.missing, w.few


def _anchors_in_last_round(valid: np.ndarray, round_length: int) -> np.ndarray:
    """[K] anchors with a valid range among the last ``round_length`` exchanges up to each."""
    heard = np.cumsum(valid.any(axis=1), axis=0)  # [K, A] valid ranges so far per anchor
    before = np.zeros_like(heard)
    before[round_length:] = heard[:-round_length]
    return (heard - before > 0).sum(axis=1)


# ------------------------------------------------------------------------------- writing
def write_sim_sequence(sim: SimSequence, seq_dir: str | Path, compress: bool = False) -> Path:
    """Write a simulated sequence: the generic files plus labels, range labels and IMU biases."""
    seq = sim.sequence
    seq_dir = write_sequence(seq, seq_dir, compress=compress)
    write_table(sim.labels, seq_dir, "labels", compress)
    k, i, j = np.nonzero(seq.mask)  # the row order of ranges.csv
    write_table(
        pd.DataFrame(
            {
                "t": seq.t[k],
                "tag_id": np.array(seq.tag_ids, dtype=object)[i],
                "anchor_id": np.array(seq.anchor_ids, dtype=object)[j],
                "true_range": sim.ranges.true[k, i, j].round(DECIMALS["ranges"]),
                "nlos": sim.ranges.nlos[k, i, j],
                "multipath": sim.ranges.multipath[k, i, j],
            }
        ),
        seq_dir,
        "range_labels",
        compress,
    )
    bias = pd.DataFrame(
        sim.imu_bias.round(DECIMALS["imu"]), columns=["bax", "bay", "baz", "bwx", "bwy", "bwz"]
    )
    bias.insert(0, "t", seq.imu_t)
    write_table(bias, seq_dir, "imu_bias", compress)
    return seq_dir


def write_dataset(
    scene: str | Mapping,
    out_dir: str | Path,
    seed: int = 0,
    plot: bool = True,
    compress: bool = False,
    overwrite: bool = False,
) -> Path:
    """Simulate every split of a scene into ``out_dir``.

    ``out_dir`` receives one directory per sequence, ``splits.yaml``, ``scene.yaml`` and (with
    ``plot``) ``scene.png``. If it already holds this very dataset (same hash) nothing is done.

    Raises:
        FileExistsError: ``out_dir`` holds something else and ``overwrite`` is False.
    """
    cfg = load_scene_config(scene)
    out_dir = Path(out_dir)
    key = config_hash(cfg, seed)
    if (out_dir / "splits.yaml").is_file():
        old = yaml.safe_load((out_dir / "splits.yaml").read_text()) or {}
        if old.get("hash") == key:
            log.info("%s already holds this dataset (hash %s)", out_dir, key)
            return out_dir
    if out_dir.exists() and any(out_dir.iterdir()):
        if not overwrite:
            raise FileExistsError(
                f"{out_dir} is not empty and holds another dataset; "
                "pass overwrite=true or choose another directory"
            )
        if not (out_dir / "splits.yaml").is_file():
            raise FileExistsError(f"{out_dir} is not a simulated dataset: refusing to replace it")
    _write_into(cfg, seed, out_dir, plot, compress, replace=True)
    return out_dir


def _write_into(cfg: dict, seed: int, dest: Path, plot: bool, compress: bool, replace: bool):
    """Write the dataset into a temporary sibling of ``dest``, then rename it into place."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
        _write_all(cfg, seed, tmp, plot, compress)
        if replace and dest.exists():
            shutil.rmtree(dest)
        try:
            os.rename(tmp, dest)
        except OSError:  # a concurrent run finished the same dataset first
            if not (dest / "splits.yaml").is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _write_all(cfg: dict, seed: int, out: Path, plot: bool, compress: bool) -> None:
    t0 = time.perf_counter()
    sim = Simulator(cfg, seed)
    names = sim.names()
    first, tests = None, []  # what the scene plot draws: the test sequences, else the first
    for split, seq_names in names.items():
        for i, name in enumerate(seq_names):
            s = sim.sequence(split, i)
            write_sim_sequence(s, out / name, compress=compress)
            first = first or (s.sequence, s.labels)
            if split == "test":
                tests.append((s.sequence, s.labels))
            log.info("%s/%s: %s", cfg["name"], name, s.sequence)
    (out / "scene.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    if plot and first is not None:
        from nrio.sim.plot import plot_scene  # matplotlib only when plotting

        tracks = tests or [first]
        if sim.layouts is None:
            plot_scene(sim.scene, tracks, out / "scene.png")
        else:  # every flight has its own anchors: draw one flight with its layout
            seq = tracks[0][0]
            lay = sim.layout_of(seq.name)
            title = f"{cfg['name']}: {seq.name} over {lay.layout_id}, o = start"
            plot_scene(sim.scene, tracks[:1], out / "scene.png", title, lay.anchors_w)
    splits = {
        "scene": cfg["name"],
        "seed": int(seed),
        "hash": sim.hash,
        "version": SIM_VERSION,
        **names,
    }
    # Written last: its presence marks a complete dataset.
    (out / "splits.yaml").write_text(yaml.safe_dump(splits, sort_keys=False))
    log.info(
        "%s: %d sequences in %.1f s",
        cfg["name"],
        sum(map(len, names.values())),
        time.perf_counter() - t0,
    )


def default_cache_root() -> Path:
    """``$NRIO_CACHE_DIR/sim`` (default ``~/.cache/nrio/sim``)."""
    return Path(os.environ.get("NRIO_CACHE_DIR", Path.home() / ".cache" / "nrio")) / "sim"


def generate_dataset(
    scene: str | Mapping, root: str | Path, seed: int = 0, plot: bool = True
) -> Path:
    """The dataset of ``scene`` and ``seed`` under ``root/<hash>``, generated if absent."""
    cfg = load_scene_config(scene)
    path = Path(root) / config_hash(cfg, seed)
    if (path / "splits.yaml").is_file():
        return path
    _write_into(cfg, seed, path, plot, compress=False, replace=False)
    return path


def ensure_dataset(scene: str | Mapping, root: str | Path | None = None, seed: int = 0) -> Path:
    """The root of a simulated dataset, generated and cached on first use.

    Args:
        scene: scene name (conf/scene/<name>.yaml) or config.
        root: cache root (default `default_cache_root`).
        seed: dataset seed.

    Returns:
        A directory with sequences ``train_000``, ..., ``val_000``, ..., ``test_000``, ... and
        ``splits.yaml`` listing them.
    """
    return generate_dataset(scene, default_cache_root() if root is None else root, seed)
