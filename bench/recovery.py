"""Heading recovery of trained runs: online passes started with a wrong heading.

    python bench/recovery.py RUN_DIR [RUN_DIR ...] [--split val] [--offsets 0,45,90,180]
        [--rotation-correction graph,none,ranging] [--data-root PATH] [--no-write]

Each run directory is one `nrio-train` run (its ``config.yaml`` and ``checkpoints/best.ckpt``).
Every sequence of the split is passed online, as the test protocol does, but from its ULS pose
turned by each yaw offset: a model that has learned to correct its heading from the ranges
returns to the truth; one that has not keeps (or flips to) a wrong heading for the whole run,
which short validation windows never show. Reported per offset, over the split's frames from
``--settle`` seconds after the start on: the share of frames with a heading error above 30
degrees, the heading (yaw) RMSE (not the full rotation: roll and pitch are left out), the xy
and xyz RMSE, and the latest time (s after the start) at which a sequence's heading error was
still above 30 degrees. Use the validation split to compare training configs; the test split
is for reporting only.

``--rotation-correction graph,none,ranging`` passes the IR variants with each way of correcting
the orientation (`RangingOdometry.rotation_correction`, switched on the trained model): the
graph's rotation output (``graph``), the IR's integrated gyro alone (``none``: do the graph's
rotation corrections hold the heading or drift it away?), or the gyro with the lever-arm yaw
step (``ranging``). The variants without an IMU have ``graph`` only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import machine, update_section  # noqa: E402

from nrio.data.splits import load_splits  # noqa: E402
from nrio.geometry.poses import quat_to_yaw  # noqa: E402
from nrio.localizer import load_model  # noqa: E402
from nrio.training.online import ModelMethod  # noqa: E402

BAD_DEG = 30.0


def heading_errors(traj, gt: np.ndarray) -> np.ndarray:
    """[T] absolute yaw error (degrees) of a trajectory against ground-truth poses [T, 7]."""
    d = quat_to_yaw(traj.poses[:, 3:7]) - quat_to_yaw(gt[:, 3:7])
    return np.degrees(np.abs(np.angle(np.exp(1j * d))))


def recovery(
    run: Path,
    split: str,
    offsets: list[float],
    settle: float,
    root: str | None,
    rotation: list[str] = ("graph",),
):
    cfg = OmegaConf.load(run / "config.yaml")
    if root:
        cfg.data.root = root
    model, info = load_model(run / "checkpoints" / "best.ckpt")
    seqs = load_splits(OmegaConf.to_container(cfg.data, resolve=True), (split,))[split]
    rows = []
    for mode, off in ((m, o) for m in rotation for o in offsets):
        if mode != "graph" and not model.uses_imu:
            continue  # only the IR variants can leave the orientation to the gyro
        model.rotation_correction = mode
        method = ModelMethod.from_checkpoint_info(model, info, start_yaw_deg=off)
        err, xy, xyz, last_bad = [], [], [], 0.0
        for seq, traj in zip(seqs, method.estimate_many(seqs), strict=True):
            t = seq.t - seq.t[0]
            gt = seq.gt_at_steps()
            e = heading_errors(traj, gt)
            late = t >= settle
            err.append(e[late])
            xy.append(np.linalg.norm(traj.poses[late, :2] - gt[late, :2], axis=1))
            xyz.append(np.linalg.norm(traj.poses[late, :3] - gt[late, :3], axis=1))
            bad = np.flatnonzero(e > BAD_DEG)
            last_bad = max(last_bad, float(t[bad[-1]]) if len(bad) else 0.0)
        e, d, d3 = np.concatenate(err), np.concatenate(xy), np.concatenate(xyz)
        rows.append(
            {
                "run": run.name,
                "rotation": mode,
                "offset": off,
                "bad": float((e > BAD_DEG).mean()),
                "yaw_rmse": float(np.sqrt((e**2).mean())),
                "xy_rmse": float(np.sqrt((d**2).mean())),
                "xyz_rmse": float(np.sqrt((d3**2).mean())),
                "last_bad_s": last_bad,
                "frames": len(e),
            }
        )
        print(rows[-1], flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--split", default="val")
    ap.add_argument("--offsets", default="0,45,90,180")
    ap.add_argument("--settle", type=float, default=5.0, help="seconds excluded after a start")
    ap.add_argument(
        "--rotation-correction",
        default="graph",
        help="comma-separated graph,none,ranging: how the IR variants correct their orientation",
    )
    ap.add_argument("--data-root", default=None, help="override the runs' data.root")
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args()
    torch.set_num_threads(1)
    offsets = [float(x) for x in args.offsets.split(",")]
    modes = args.rotation_correction.split(",")
    rows = [
        r
        for run in args.runs
        for r in recovery(run, args.split, offsets, args.settle, args.data_root, modes)
    ]
    lines = [
        f"| run | rotation correction | start yaw offset [deg] | frames > {BAD_DEG:.0f} deg "
        "| yaw RMSE [deg] | xy RMSE [m] | xyz RMSE [m] | last frame > 30 deg [s] |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['run']} | {r['rotation']} | {r['offset']:.0f} | {100 * r['bad']:.1f} % "
            f"| {r['yaw_rmse']:.1f} | {r['xy_rmse']:.4f} | {r['xyz_rmse']:.4f} "
            f"| {r['last_bad_s']:.1f} |"
        )
    table = "\n".join(lines)
    print(table)
    if not args.no_write:
        body = (
            f"`python bench/recovery.py RUN_DIR ... --split {args.split} --offsets "
            f"{args.offsets} --rotation-correction {args.rotation_correction}`: online "
            f"passes over the {args.split} split from the ULS pose turned by each yaw offset "
            f"(with each rotation correction asked for); figures over the frames "
            f"from {args.settle:g} s after the start on. {machine()}\n\n{table}"
        )
        update_section("Heading recovery (trained runs)", body)


if __name__ == "__main__":
    main()
