"""ULS on a simulated scene, split by condition: ``python -m nrio.sim.report scene=tunnel``.

Hydra overrides as for ``nrio-sim`` (``scene=...``, ``seed=...``, ``scene.splits.test.count=2``),
plus ``+split=val`` (default test) and ``+root=DIR`` (default: the simulator cache). The dataset
is generated on first use (`ensure_dataset`). Per residual and per subset of frames (all,
inside/outside the anchors' hull, normal / anchor-loss window / its 1-2 anchor moments) it prints
the position RMSE of ULS and the RMS of the Cramér-Rao bound of the Gaussian part of the channel
(sigma(d) at the true geometry): RMSE / CRLB shows how far bias, NLOS and multipath push ULS
from the Gaussian ideal. Next to them, the RMS of the causal bound of an estimator that fuses
the ranges with the IMU (`filter_position_bound`): with the installation's per-pair biases
known (``filter``, as an estimator trained on the same installation can learn them) and
unknown (``filter_nocal``): what no online method, learned or classical, can beat.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

from nrio.baselines.uls import ULS
from nrio.data.folder import read_split
from nrio.evaluation.metrics import frame_errors
from nrio.geometry.crlb import filter_position_bound, position_crlb
from nrio.geometry.poses import tag_positions_w
from nrio.sim.generate import Simulator, ensure_dataset, load_scene_config
from nrio.sim.labels import labels_at, read_labels, read_range_labels, read_splits
from nrio.training.prepare import height_prior


def _subsets(labels) -> dict[str, np.ndarray]:
    inside = labels["inside_hull"].to_numpy()
    missing = labels["missing_window"].to_numpy()
    few = labels["few_anchors"].to_numpy()
    return {
        "all": np.ones(len(labels), dtype=bool),
        "inside_hull": inside,
        "outside_hull": ~inside,
        "normal": ~missing,
        "missing": missing & ~few,
        "few_anchors": few,
    }


WELL_POSED = 10.0  # m: frames whose position CRLB exceeds this are unobservable in practice
RESAMPLE_HZ = 10.0  # Hz: steps assembled from round-robin ranges (conf/data/sim_rover.yaml)
RESAMPLE_MAX_AGE_S = 0.25  # s: oldest range a step holds


def uls_report(
    scene,
    seed: int = 0,
    root: str | Path | None = None,
    split: str = "test",
    residuals: tuple[str, ...] = ("range", "squared"),
) -> list[dict]:
    """ULS position errors on a simulated split, pooled over its sequences, per subset.

    Returns:
        rows with ``residual``, ``subset``, ``frames``, ``valid`` (fraction of frames ULS
        solved; the others carry the last solved pose), RMSE ``xy``, ``xyz``, ``z`` over all
        frames, ``xyz_median``, RMSE ``xy_valid``, ``xyz_valid`` over the solved frames, and
        ``crlb`` (RMS of the per-frame bound over the well-posed frames, bound < `WELL_POSED`;
        xy for planar scenes, xyz otherwise) with ``ratio`` = ULS RMSE / crlb over the solved,
        well-posed frames and ``well_posed`` (their fraction); for scenes with an IMU
        ``filter`` and ``filter_nocal`` (RMS over all frames of the causal xyz bound, the pair
        biases known / unknown with the simulator's std; `causal_bounds`) and ``filter_z``.

    Round-robin scenes are evaluated on steps assembled at `RESAMPLE_HZ` (each pair's latest
    range at most `RESAMPLE_MAX_AGE_S` old, as ``data.resample_hz`` does), with the labels of
    the latest stored step (`labels_at`) and sigma(d) at the true distances of the step.
    """
    cfg = load_scene_config(scene)
    ds = ensure_dataset(cfg, root=root, seed=seed)
    names = read_splits(ds)[split]
    sim = Simulator(cfg, seed)  # the true anchors and the channel's sigma(d)
    if sim.uwb.schedule == "round_robin":
        seqs = read_split(ds, names, resample_hz=RESAMPLE_HZ, resample_max_age_s=RESAMPLE_MAX_AGE_S)
        labels = [labels_at(read_labels(ds / n), seq.t) for n, seq in zip(names, seqs, strict=True)]
        sigmas = [geometric_sigma(sim, seq) for seq in seqs]
    else:
        seqs = read_split(ds, names)
        labels = [read_labels(ds / n) for n in names]
        sigmas = [channel_sigma(sim, ds, seq) for seq in seqs]
    crlb = []
    for seq, sigma in zip(seqs, sigmas, strict=True):
        if seq.num_tags == 1 and not seq.meta.planar:  # one tag: orientation not in the ranges
            crlb.append(tag_position_crlb(sim.layout_of(seq.name).anchors_w, seq, sigma))
            continue
        crlb.append(
            position_crlb(
                sim.layout_of(seq.name).anchors_w,  # the flight's true anchors
                seq.tags_b,
                seq.gt_at_steps(),
                sigma,
                seq.mask,
                planar=seq.meta.planar,
            ).numpy()
        )
    crlb = np.concatenate(crlb)
    causal = causal_bounds(sim, ds, seqs, sigmas) if not seqs[0].meta.planar else None
    posed = crlb < WELL_POSED
    subsets = {k: np.concatenate([_subsets(lab)[k] for lab in labels]) for k in _subsets(labels[0])}
    rows = []
    rms = lambda x: float(np.sqrt(np.mean(x**2))) if len(x) else float("nan")  # noqa: E731
    for residual in residuals:
        method = ULS(residual=residual)
        errs, valid = [], []
        for seq in seqs:
            traj = method.estimate(seq)
            errs.append(frame_errors(traj, seq))
            valid.append(traj.valid)
        err = {k: np.concatenate([e[k] for e in errs]) for k in ("xy", "xyz", "z")}
        valid = np.concatenate(valid)
        for name, sel in subsets.items():
            if not sel.any() or (name != "all" and sel.all()):  # empty, or the same as all
                continue
            ok, good = sel & valid, sel & valid & posed
            rows.append(
                {
                    "scene": cfg["name"],
                    "residual": residual,
                    "subset": name,
                    "frames": int(sel.sum()),
                    "valid": float(valid[sel].mean()),
                    **{k: rms(err[k][sel]) for k in ("xy", "xyz", "z")},
                    "xyz_median": float(np.median(err["xyz"][sel])),
                    "xy_valid": rms(err["xy"][ok]),
                    "xyz_valid": rms(err["xyz"][ok]),
                    "crlb": rms(crlb[good]),
                    "ratio": rms(err["xyz"][good]) / rms(crlb[good])
                    if good.any()
                    else float("nan"),
                    "well_posed": float(posed[sel].mean()),
                    **({k: rms(v[sel]) for k, v in causal.items()} if causal is not None else {}),
                }
            )
    return rows


def tag_position_crlb(anchors_w: np.ndarray, seq, sigma: np.ndarray) -> np.ndarray:
    """[T] position CRLB (m) of a single tag, its orientation known: ranges from one tag do
    not hold the body's orientation (`position_crlb` needs it from several tags); inf where the
    ranges of a step do not fix the position."""
    q = tag_positions_w(seq.gt_at_steps(), seq.tags_b)[:, 0]  # [T, 3]
    u = q[:, None] - anchors_w[None]
    u /= np.linalg.norm(u, axis=-1, keepdims=True).clip(1e-12)
    w = seq.mask[:, 0] / sigma[:, 0] ** 2  # [T, A]
    F = np.einsum("tai,ta,taj->tij", u, w, u)
    out = np.full(len(q), np.inf)
    ok = np.linalg.cond(F) < 1e12
    out[ok] = np.sqrt(np.trace(np.linalg.inv(F[ok]), axis1=1, axis2=2))
    return out


def geometric_sigma(sim: Simulator, seq) -> np.ndarray:
    """[T, M, A] sigma(d) at the true tag-anchor distances of each step (1 where nothing was
    measured): for steps that are not the stored ones (resampled round-robin ranges)."""
    q = tag_positions_w(seq.gt_at_steps(), seq.tags_b)
    d = np.linalg.norm(q[:, :, None] - sim.layout_of(seq.name).anchors_w[None, None], axis=-1)
    return np.where(seq.mask, sim.uwb.sigma_at(d), 1.0)


def channel_sigma(sim: Simulator, root: Path, seq) -> np.ndarray:
    """[T, M, A] std of the Gaussian part of the channel, sigma(d) at each measured range's
    true distance (1 where nothing was measured)."""
    rl = read_range_labels(root / seq.name)
    sigma = np.ones(seq.ranges.shape)
    k, i, j = np.nonzero(seq.mask)
    sigma[k, i, j] = sim.uwb.sigma_at(rl["true_range"].to_numpy())
    return sigma


def causal_bounds(sim: Simulator, root: Path, seqs, sigmas) -> dict[str, np.ndarray]:
    """Per frame of the sequences ``seqs`` of a simulated dataset (``sigmas``: their
    `channel_sigma`): the xyz (and z) bound of a causal range + IMU estimator,
    `filter_position_bound` with the simulator's own noise.

    The start position's prior is 1 m in x and y (the first ranges fix them) and, in z, the
    spread of the train flights' heights: what a learned estimator can know before its first
    range. Returns ``filter`` (pair biases known), ``filter_nocal`` (unknown, the
    installation's ``pair_bias_std``) and ``filter_z`` (known), each [sum of T].
    """
    resample = (
        {"resample_hz": RESAMPLE_HZ, "resample_max_age_s": RESAMPLE_MAX_AGE_S}
        if sim.uwb.schedule == "round_robin"
        else {}
    )
    train = read_split(root, read_splits(root)["train"], **resample)
    if any(s.meta.planar for s in train):  # the height is known
        z_std = 1e-3
    else:  # the train flights' heights: what model.start_height_prior fuses with
        z_std = height_prior(train)[1] if train else 1.0
    kw = dict(
        accel_noise_density=sim.imu.accel_noise_density,
        accel_bias_random_walk=sim.imu.accel_bias_random_walk,
        accel_bias_init=sim.imu.accel_bias_init,
        prior_pos_std=(1.0, 1.0, z_std),
    )
    out: dict[str, list] = {"filter": [], "filter_nocal": [], "filter_z": []}
    for seq, sigma in zip(seqs, sigmas, strict=True):
        anchors = sim.layout_of(seq.name).anchors_w
        args = (anchors, seq.tags_b, seq.gt_at_steps(), seq.t, sigma, seq.mask)
        known = filter_position_bound(*args, **kw).numpy()
        unknown = filter_position_bound(*args, pair_bias_std=sim.uwb.pair_bias_std, **kw).numpy()
        out["filter"].append(np.linalg.norm(known, axis=-1))
        out["filter_nocal"].append(np.linalg.norm(unknown, axis=-1))
        out["filter_z"].append(known[:, 2])
    return {k: np.concatenate(v) for k, v in out.items()}


def format_rows(rows: list[dict]) -> str:
    """A fixed-width table of `uls_report` rows."""
    return pd.DataFrame(rows).to_string(index=False, float_format=lambda x: f"{x:.3f}")


def sim_config(argv: list[str] | None = None):
    """conf/sim.yaml composed with the Hydra overrides ``argv`` (default: the command line)."""
    from hydra import compose, initialize_config_dir

    from nrio.config import config_dir

    argv = sys.argv[1:] if argv is None else argv
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        return compose(config_name="sim", overrides=argv)


def main(argv: list[str] | None = None) -> list[dict]:
    cfg = sim_config(argv)
    rows = uls_report(
        cfg.scene, seed=int(cfg.seed), root=cfg.get("root"), split=str(cfg.get("split", "test"))
    )
    print(format_rows(rows))
    return rows


if __name__ == "__main__":
    main()
