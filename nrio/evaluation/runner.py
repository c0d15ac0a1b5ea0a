"""Run a method over dataset splits: trajectories, TUM files, and flat metrics.

Metric keys are ``<method>/<split>/<metric>`` (pooled over all frames of the split),
``<method>/<split>/<sequence>/<metric>`` and, for sequences with condition labels (simulated
data), ``<method>/<split>/cond/<condition>/<metric>`` (pooled over the frames of the condition,
`nrio.evaluation.conditions.CONDITIONS`) and ``<method>/<split>/flights/<group>/<metric>``
(pooled over the labelled frames of the flights of the group,
`nrio.evaluation.conditions.flight_group`) with ``.../flights/<group>/count``, the number of
its flights; see docs/data_format.md for the list.
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from pathlib import Path

import numpy as np

from nrio.data.sequence import Sequence
from nrio.data.trajectory import Trajectory
from nrio.evaluation.conditions import (
    CONDITIONS,
    FLIGHT_GROUPS,
    align_labels,
    condition_masks,
    errors_frame,
    flight_group,
    labels_for,
    recovery_times,
    write_errors_csv,
)
from nrio.evaluation.metrics import (
    LOW_VALID_FRACTION,
    concat_errors,
    frame_errors,
    gt_covered,
    summarize,
)
from nrio.evaluation.tum import write_tum
from nrio.geometry.poses import interpolate_poses

log = logging.getLogger("nrio.evaluation")


def safe_name(name: str) -> str:
    """A file-name-safe form of a sequence name such as ``fast[0.85:1]``."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_")


def pooled_metrics(prefix: str, parts: list[tuple[dict[str, np.ndarray], np.ndarray]]) -> dict:
    """`summarize` of the frames of ``parts`` ((errors, valid) per sequence) pooled, the keys
    prefixed by ``prefix``; empty without any part (no keys rather than NaN figures)."""
    if not parts:
        return {}
    pooled = concat_errors([e for e, _ in parts])
    valid = np.concatenate([v for _, v in parts])
    return {f"{prefix}{k}": v for k, v in summarize(pooled, valid).items()}


def _frames(err: dict[str, np.ndarray], valid: np.ndarray, sel: np.ndarray) -> tuple:
    return {k: e[sel] for k, e in err.items()}, valid[sel]


def evaluate_method(
    method,
    splits: dict[str, list[Sequence]],
    out_dir: str | Path | None = None,
    warmup: bool = True,
    data_root: str | Path | None = None,
) -> tuple[dict[str, float], dict[str, dict[str, Trajectory]]]:
    """Estimate every sequence of every split and score it.

    Args:
        method: has ``name`` and ``estimate(Sequence) -> Trajectory`` (and optionally
            ``estimate_many(list[Sequence]) -> list[Trajectory]``, used when present).
        splits: split name -> sequences.
        out_dir: if given, TUM files go to
            ``out_dir/trajectories/<method>/<split>/<seq>[.gt].tum`` and per-frame errors to
            ``<seq>.errors.csv`` beside them.
        warmup: run once on a short slice before timing (start-up excluded from frames_per_s).
        data_root: the dataset directory, where condition labels (``<seq>/labels.csv``) are
            looked for first (simulated data in the simulator's cache is found without it).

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
        parts, valids, frames, seconds, outside = [], [], 0, 0.0, 0
        cond_parts: dict[str, list] = {c: [] for c in CONDITIONS}
        flight_parts: dict[str, list] = {g: [] for g in FLIGHT_GROUPS}
        recovery: list[float] = []
        recovery_before: list[float] = []
        recovery_xy: list[float] = []
        base = None if out_dir is None else Path(out_dir) / "trajectories" / name / split
        trajectories[split] = {}
        batched = None
        if hasattr(method, "estimate_many"):  # e.g. a neural model: one batched pass
            t0 = time.perf_counter()
            batched = dict(zip([s.name for s in seqs], method.estimate_many(seqs), strict=True))
            seconds += time.perf_counter() - t0
        for seq in seqs:
            t0 = time.perf_counter()
            traj = batched[seq.name] if batched is not None else method.estimate(seq)
            seconds += time.perf_counter() - t0
            frames += len(seq)
            trajectories[split][seq.name] = traj
            if base is not None:
                write_tum(base / f"{safe_name(seq.name)}.tum", traj.t, traj.poses)
            if not seq.has_gt:
                continue
            # Only frames inside the ground truth's span are scored; the others are counted.
            covered = gt_covered(seq, traj.t)
            outside += int((~covered).sum())
            if not covered.any():
                log.warning(
                    "%s/%s/%s: no frame lies inside the ground truth's span: not scored",
                    name,
                    split,
                    seq.name,
                )
                continue
            traj = traj if covered.all() else traj.subset(covered)
            if base is not None:
                write_tum(
                    base / f"{safe_name(seq.name)}.gt.tum",
                    traj.t,
                    interpolate_poses(seq.gt_t, seq.gt, traj.t),
                )
            err = frame_errors(traj, seq)
            parts.append(err)
            valids.append(traj.valid)
            for k, v in summarize(err, traj.valid).items():
                metrics[f"{name}/{split}/{seq.name}/{k}"] = v
            if not covered.all():
                metrics[f"{name}/{split}/{seq.name}/frames_outside_gt"] = int((~covered).sum())
            labels = labels_for(seq, data_root)
            aligned = found = None
            if labels is not None:
                aligned, found = align_labels(labels, traj.t)
                masks = condition_masks(aligned, found)
                for c, sel in masks.items():
                    if sel.any():
                        cond_parts[c].append(_frames(err, traj.valid, sel))
                group = flight_group(aligned, found)
                if group is not None:  # the flight's labelled frames, as in the cond keys
                    flight_parts[group].append(_frames(err, traj.valid, found))
                if masks["missing"].any() and masks["normal"].any():
                    normal_rmse = float(np.sqrt(np.mean(err["xyz"][masks["normal"]] ** 2)))
                    args = (traj.t, err["xyz"], masks["missing"], normal_rmse)
                    recovery += recovery_times(*args)
                    recovery_before += recovery_times(*args, or_before=True)
                    normal_xy = float(np.sqrt(np.mean(err["xy"][masks["normal"]] ** 2)))
                    recovery_xy += recovery_times(traj.t, err["xy"], masks["missing"], normal_xy)
            if base is not None:
                write_errors_csv(
                    base / f"{safe_name(seq.name)}.errors.csv",
                    errors_frame(traj.t, err, traj.valid, aligned, found),
                )
        if parts:
            for k, v in summarize(concat_errors(parts), np.concatenate(valids)).items():
                metrics[f"{name}/{split}/{k}"] = v
            if outside:
                metrics[f"{name}/{split}/frames_outside_gt"] = outside
                log.info(
                    "%s/%s: %d frame(s) outside the ground truth's span were not scored",
                    name,
                    split,
                    outside,
                )
            valid_fraction = metrics[f"{name}/{split}/valid_fraction"]
            if valid_fraction < LOW_VALID_FRACTION:
                metrics[f"{name}/{split}/low_valid"] = 1
                log.warning(
                    "%s/%s: the method estimated only %.1f %% of the frames (the rest carry an "
                    "earlier pose): its figures describe held poses, not estimates",
                    name,
                    split,
                    100 * valid_fraction,
                )
        for c, cp in cond_parts.items():
            metrics.update(pooled_metrics(f"{name}/{split}/cond/{c}/", cp))
        for g, fp in flight_parts.items():  # a group without flights gives no keys
            if fp:
                metrics.update(pooled_metrics(f"{name}/{split}/flights/{g}/", fp))
                metrics[f"{name}/{split}/flights/{g}/count"] = len(fp)
        if recovery:  # after the missing-anchor windows (see conditions.recovery_times)
            metrics[f"{name}/{split}/cond/missing/recovery_s_max"] = max(recovery)
            metrics[f"{name}/{split}/cond/missing/recovery_s_mean"] = float(np.mean(recovery))
            metrics[f"{name}/{split}/cond/missing/windows"] = float(len(recovery))
            # ... or back to the error before the window, if that was higher
            metrics[f"{name}/{split}/cond/missing/recovery_or_before_s_max"] = max(recovery_before)
            # ... or of the horizontal error against the normal xy RMSE (the tunnel's height is
            # not observable from a frame's ranges: docs/simulator.md)
            metrics[f"{name}/{split}/cond/missing/recovery_xy_s_max"] = max(recovery_xy)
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
