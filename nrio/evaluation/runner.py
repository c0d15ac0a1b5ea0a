"""Run a method over dataset splits: trajectories, TUM files, and flat metrics.

Metric keys are ``<method>/<split>/<metric>`` (pooled over all frames of the split) and
``<method>/<split>/<sequence>/<metric>``; see docs/data_format.md for the list.
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

import numpy as np

from nrio.data.sequence import Sequence
from nrio.data.trajectory import Trajectory
from nrio.evaluation.metrics import concat_errors, frame_errors, summarize
from nrio.evaluation.tum import write_tum
from nrio.geometry.poses import interpolate_poses


def safe_name(name: str) -> str:
    """A file-name-safe form of a sequence name such as ``fast[0.85:1]``."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_")


def evaluate_method(
    method,
    splits: dict[str, list[Sequence]],
    out_dir: str | Path | None = None,
    warmup: bool = True,
) -> tuple[dict[str, float], dict[str, dict[str, Trajectory]]]:
    """Estimate every sequence of every split and score it.

    Args:
        method: has ``name`` and ``estimate(Sequence) -> Trajectory``.
        splits: split name -> sequences.
        out_dir: if given, TUM files go to
            ``out_dir/trajectories/<method>/<split>/<seq>[.gt].tum``.
        warmup: run once on a short slice before timing (start-up excluded from frames_per_s).

    Returns:
        (flat metrics, trajectories by split and sequence name)
    """
    metrics: dict[str, float] = {}
    trajectories: dict[str, dict[str, Trajectory]] = {}
    name = method.name
    for split, seqs in splits.items():
        if not seqs:
            continue
        if warmup:
            method.estimate(seqs[0].time_slice(0, min(len(seqs[0]), 200)))
        parts, valids, frames, seconds = [], [], 0, 0.0
        trajectories[split] = {}
        for seq in seqs:
            t0 = time.perf_counter()
            traj = method.estimate(seq)
            seconds += time.perf_counter() - t0
            frames += len(seq)
            trajectories[split][seq.name] = traj
            if out_dir is not None:
                base = Path(out_dir) / "trajectories" / name / split
                write_tum(base / f"{safe_name(seq.name)}.tum", traj.t, traj.poses)
                if seq.has_gt:
                    write_tum(
                        base / f"{safe_name(seq.name)}.gt.tum",
                        traj.t,
                        interpolate_poses(seq.gt_t, seq.gt, traj.t),
                    )
            if not seq.has_gt:
                continue
            err = frame_errors(traj, seq)
            parts.append(err)
            valids.append(traj.valid)
            for k, v in summarize(err, traj.valid).items():
                metrics[f"{name}/{split}/{seq.name}/{k}"] = v
        if parts:
            for k, v in summarize(concat_errors(parts), np.concatenate(valids)).items():
                metrics[f"{name}/{split}/{k}"] = v
        metrics[f"{name}/{split}/frames_per_s"] = frames / max(seconds, 1e-12)
    return metrics, trajectories


def write_json(path: str | Path, obj: dict) -> Path:
    """Write JSON atomically; refuses NaN/inf (which JSON cannot represent faithfully)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path
