"""Compare runs: aggregate ``metrics.json`` of many run directories into the paper's tables.

A run directory is one that holds ``metrics.json``, ``config.yaml`` or ``.hydra/config.yaml``
(``nrio-train`` and ``nrio-eval`` write them; a multirun directory holds one per job). Runs are
grouped by scene (the ``experiment`` override, else the ``data`` override, else Hydra's
``experiment`` choice) and variant (the model's name plus the run's command-line overrides other
than ``seed``, ``model``, ``experiment``, ``ckpt_path`` (a resumed run), ``ckpt`` (a
prediction's checkpoint), ``threads`` and ``hydra...`` (how a run was computed) and those that
all runs share); each group's figures are
the mean and sample standard deviation over its runs (seeds). The baselines evaluated in every
run (``uls``, ``uls_calib``, ...) are rows too: runs that give them identical figures (same
data, deterministic method) count once.

An ``nrio-predict`` run (a trained checkpoint passed over other sequences) is grouped as the
training run whose checkpoint it passed (its ``trained`` record, `trained_run`: scene, model,
seed, overrides), plus its own overrides other than ``ckpt`` (``rotation_correction=ranging``):
so that several checkpoints passed over the same new flights compare as their training runs do.
One that names other data (``data=sim_rover_seen``) is in that data's scene, beside the
baselines evaluated there (``nrio-eval data=sim_rover_seen``); the splits it skips
(``data.val=[]``) are no part of its variant.

A run without ``metrics.json`` is ``failed``, one whose ``metrics.json`` lacks the model's figures
of the split is ``missing``: both are listed as rows of their own, never dropped.

Outputs (`write_report`): ``compare.md``, ``compare.csv`` and the PNGs ``ape_box.png``,
``trajectories.png`` and ``error_over_time.png`` (see docs/sweeps.md).
"""

from __future__ import annotations

import json
import math
import os
import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from nrio.evaluation.conditions import CONDITIONS, FLIGHT_GROUPS, read_errors_csv
from nrio.evaluation.tum import read_tum

RUN_MARKERS = ("metrics.json", "config.yaml", ".hydra/config.yaml")
# ckpt_path: a resumed run; ckpt: a prediction; threads: how the run was computed, not what
GROUPING_EXCLUDED = {"seed", "model", "experiment", "ckpt_path", "ckpt", "threads"}
PASSED_NO_SPLIT = re.compile(r"data\.(train|val|test)=\[\]")  # a prediction that skips a split
BASELINE_ORDER = ("uls", "uls_calib", "uls_knn", "ekf_cv", "eskf")
LOW_VALID = "estimated < 50 % of frames"  # the status of a row with a low_valid split
METRIC_TITLES = {
    "ape_xy_rmse": "xy",
    "ape_xyz_rmse": "xyz",
    "ape_z_rmse": "z",
    "ape_rot_deg_rmse": "rot",
}
SKIP_DIRS = {"trajectories", "checkpoints", "tensorboard", "lightning_logs", ".hydra"}


# ------------------------------------------------------------------------------------ runs
@dataclass
class Run:
    """One run directory and what was read from it."""

    path: Path
    scene: str
    model: str | None  # the trained model's method name (None: an nrio-eval run)
    seed: int | None
    extras: tuple[str, ...]  # the overrides that make the variant (seed etc. excluded)
    metrics: dict[str, float] | None
    status: str = "ok"  # ok | failed | missing
    reason: str = ""
    common: frozenset[str] = frozenset()  # overrides shared by all runs: left out of the label

    @property
    def variant(self) -> str:
        name = self.model or "(eval)"
        extras = [e for e in self.extras if e not in self.common]
        return f"{name} {' '.join(extras)}" if extras else name

    @property
    def diverged_epoch(self) -> int | None:
        """The epoch after which ``callbacks.divergence`` stopped the run (None: it did not)."""
        v = (self.metrics or {}).get(f"{self.model}/train/diverged_epoch")
        return None if v is None else int(v)

    @property
    def methods(self) -> list[str]:
        """Method names with figures in metrics.json."""
        return sorted({k.split("/", 1)[0] for k in self.metrics or {}})


def find_runs(paths: list[str | Path]) -> list[Path]:
    """Run directories under (or at) each path, sorted, without descending into a run."""
    out: list[Path] = []

    def walk(d: Path) -> None:
        if any((d / m).is_file() for m in RUN_MARKERS):
            out.append(d)
            return
        for sub in sorted(p for p in d.iterdir() if p.is_dir() and p.name not in SKIP_DIRS):
            walk(sub)

    for p in paths:
        p = Path(p)
        if not p.is_dir():
            raise FileNotFoundError(f"no such run or multirun directory: {p}")
        walk(p)
    return sorted(dict.fromkeys(out))


def _load_yaml(path: Path):
    try:
        return yaml.safe_load(path.read_text()) if path.is_file() else None
    except yaml.YAMLError:
        return None


def _override_key(o: str) -> str:
    return o.split("=", 1)[0].lstrip("+~")


def _is_grouping(o: str) -> bool:
    key = _override_key(o)
    return "=" in o and key not in GROUPING_EXCLUDED and not key.startswith("hydra")


def run_overrides(path: Path) -> list[str]:
    """The command-line overrides of a run directory: Hydra's record of them, else the name of
    the sweep subdir (Hydra's override_dirname)."""
    overrides = _load_yaml(path / ".hydra" / "overrides.yaml")
    if not isinstance(overrides, list):
        overrides = path.name.split(",") if "=" in path.name else []
    return [str(o) for o in overrides]


def trained_run(ckpt: str | Path, model: str) -> dict:
    """What `read_run` needs to group an ``nrio-predict`` run with the training run of its
    checkpoint: ``{run, scene, model, seed, overrides}``. A checkpoint outside an ``nrio-train``
    run directory (``RUN/checkpoints/*.ckpt`` next to ``RUN/config.yaml``) gives the model's
    name alone."""
    record = {"run": None, "scene": None, "model": model, "seed": None, "overrides": []}
    folder = Path(ckpt).resolve().parent
    run = folder.parent
    if folder.name != "checkpoints" or not (run / "config.yaml").is_file():
        return record
    source = read_run(run)
    record.update(run=str(run), scene=source.scene, seed=source.seed, overrides=list(source.extras))
    return record


def read_run(path: str | Path, split: str = "test") -> Run:
    """Read one run directory (config, overrides, Hydra's choices, metrics) and judge it."""
    path = Path(path)
    cfg = _load_yaml(path / "config.yaml") or _load_yaml(path / ".hydra" / "config.yaml") or {}
    overrides = run_overrides(path)
    trained = cfg.get("trained") if isinstance(cfg.get("trained"), dict) else None
    own_data = None
    if trained:  # nrio-predict: the training run's variant, plus this run's own overrides
        own_data = next((o.split("=", 1)[1] for o in overrides if o.startswith("data=")), None)
        # the splits it did not pass (data.val=[]) change none of its figures
        overrides = [o for o in overrides if not PASSED_NO_SPLIT.fullmatch(o)]
        overrides = [str(o) for o in trained.get("overrides") or []] + overrides
    ov = {_override_key(o): o.split("=", 1)[1] for o in overrides if "=" in o}
    hydra_cfg = _load_yaml(path / ".hydra" / "hydra.yaml") or {}
    choices = ((hydra_cfg.get("hydra") or {}).get("runtime") or {}).get("choices") or {}

    metrics = None
    status, reason = "ok", ""
    mpath = path / "metrics.json"
    if mpath.is_file():
        try:
            metrics = {k: float(v) for k, v in json.loads(mpath.read_text()).items()}
        except (ValueError, TypeError, AttributeError) as e:
            status, reason = "failed", f"unreadable metrics.json: {e}"
    else:
        status, reason = "failed", "no metrics.json (the run stopped early: see its log)"

    model = (cfg.get("model") or {}).get("name") if isinstance(cfg.get("model"), dict) else None
    if trained:
        model = trained.get("model")
    if model is None and metrics:  # nrio-train writes <model>/train/wall_s for the model only
        models = [k.split("/")[0] for k in metrics if k.endswith("/train/wall_s")]
        model = models[0] if models else None
    if model is None and "method" not in cfg:  # nrio-eval runs have a method, no model
        model = ov.get("model") or choices.get("model")
    seed = trained.get("seed") if trained else cfg.get("seed", ov.get("seed"))
    try:
        seed = None if seed is None else int(seed)
    except (TypeError, ValueError):
        seed = None
    # The scene: the experiment named on the command line, else the data named there, else
    # Hydra's choices (the default experiment); a prediction's: the data it passed when it
    # names other data, else its training run's.
    scene = own_data or (trained or {}).get("scene") or ov.get("experiment") or ov.get("data")
    scene = scene or choices.get("experiment") or choices.get("data") or "-"
    extras = tuple(sorted(o for o in overrides if _is_grouping(o) and o != f"data={scene}"))
    if status == "ok" and model is not None:
        if not any(k.startswith(f"{model}/{split}/") for k in metrics):
            status, reason = "missing", f"metrics.json has no {model}/{split}/... figures"
    run = Run(path, str(scene), model, seed, extras, metrics, status, reason)
    if status == "ok" and run.diverged_epoch is not None:  # figures of its best checkpoint
        run.reason = (
            f"diverged in training, stopped after epoch {run.diverged_epoch} (callbacks.divergence)"
        )
    return run


def drop_common_overrides(runs: list[Run]) -> list[str]:
    """Leave the overrides that every run shares (``debug=smoke``, ``threads=1``) out of the
    variant labels; returns them."""
    if not runs:
        return []
    common = set(runs[0].extras).intersection(*(r.extras for r in runs[1:]))
    for r in runs:
        r.common = frozenset(common)
    return sorted(common)


# ------------------------------------------------------------------------------ aggregation
@dataclass
class Row:
    """One row of the tables: a model variant, a baseline, or a run that failed."""

    scene: str
    method: str  # the label shown
    kind: str  # model | baseline | failed | missing
    runs: list[Run] = field(default_factory=list)
    values: dict[str, list[float]] = field(default_factory=dict)  # metric key -> per-run values
    status: str = "ok"

    def stats(self, key: str) -> tuple[float, float, int]:
        v = np.asarray(self.values.get(key, []), float)
        if len(v) == 0:
            return math.nan, math.nan, 0
        return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0, len(v)


def metric_keys(
    split: str, metrics: list[str], conditions: list[str], flights: list[str] = ()
) -> list[str]:
    """Keys (without the method) of the table cells: ``<split>/<metric>``, ``<split>/cond/...``
    and ``<split>/flights/<group>/<metric>`` with ``<split>/flights/<group>/count``."""
    keys = [f"{split}/{m}" for m in metrics]
    keys += [f"{split}/cond/{c}/{m}" for c in conditions for m in metrics]
    keys += [f"{split}/flights/{g}/{m}" for g in flights for m in [*metrics, "count"]]
    return keys


def present_conditions(runs: list[Run], split: str) -> list[str]:
    found = {
        k.split("/")[3]
        for r in runs
        for k in r.metrics or {}
        if k.count("/") == 4 and k.split("/")[1:3] == [split, "cond"]
    }
    return [c for c in CONDITIONS if c in found]


def present_flight_groups(runs: list[Run], split: str) -> list[str]:
    """The flight groups (`FLIGHT_GROUPS`) with figures of the split in some run."""
    found = {
        k.split("/")[3]
        for r in runs
        for k in r.metrics or {}
        if k.count("/") == 4 and k.split("/")[1:3] == [split, "flights"]
    }
    return [g for g in FLIGHT_GROUPS if g in found]


def _baseline_rank(name: str) -> tuple[int, str]:
    return (BASELINE_ORDER.index(name) if name in BASELINE_ORDER else len(BASELINE_ORDER), name)


def aggregate(runs: list[Run], split: str, metrics: list[str]) -> tuple[list[Row], list[str]]:
    """Rows of the comparison (models, baselines, failed runs) and the conditions present."""
    conds = present_conditions(runs, split)
    keys = metric_keys(split, metrics, conds, present_flight_groups(runs, split))
    rows: list[Row] = []
    for scene in sorted({r.scene for r in runs}):
        in_scene = [r for r in runs if r.scene == scene]
        groups: dict[str, list[Run]] = defaultdict(list)
        for r in in_scene:
            if r.model is not None:
                groups[r.variant].append(r)
        for variant in sorted(groups):
            group = sorted(groups[variant], key=lambda r: (r.seed is None, r.seed, str(r.path)))
            ok = [r for r in group if r.status == "ok"]
            row = Row(scene, variant, "model", group)
            for r in ok:
                for k in keys:
                    v = r.metrics.get(f"{r.model}/{k}")
                    if v is not None:
                        row.values.setdefault(k, []).append(v)
            bad = len(group) - len(ok)
            row.status = "ok" if not bad else f"{len(ok)}/{len(group)} ok"
            diverged = sum(r.diverged_epoch is not None for r in ok)
            if diverged:  # their figures are in the mean: say so beside it
                row.status += f", {diverged} diverged"
            low = sum(bool(r.metrics.get(f"{r.model}/{split}/low_valid")) for r in ok)
            if low:
                row.status += f", {LOW_VALID} in {low} run(s)"
            rows.append(row)
            for r in group:
                if r.status != "ok":
                    rows.append(Row(scene, f"{variant} seed={r.seed}", r.status, [r], {}, r.status))
        # Baselines: every method in metrics.json other than the run's model.
        base: dict[str, list[tuple[Run, tuple]]] = defaultdict(list)
        for r in in_scene:
            for m in r.methods:
                if m == r.model:
                    continue
                vec = tuple(r.metrics.get(f"{m}/{k}") for k in keys)
                if all(v is None for v in vec):
                    continue
                base[m].append((r, vec))
        for m in sorted(base, key=_baseline_rank):
            row = Row(scene, m, "baseline", [r for r, _ in base[m]])
            if any(r.metrics.get(f"{m}/{split}/low_valid") for r, _ in base[m]):
                row.status = LOW_VALID
            seen = set()
            for _, vec in base[m]:
                sig = tuple(None if v is None else round(v, 9) for v in vec)
                if sig in seen:  # deterministic: the same figures from another run
                    continue
                seen.add(sig)
                for k, v in zip(keys, vec, strict=True):
                    if v is not None:
                        row.values.setdefault(k, []).append(v)
            rows.append(row)
        for r in in_scene:  # eval runs without any figure, and other failures without a model
            if r.model is None and r.status != "ok":
                rows.append(Row(scene, r.path.name, r.status, [r], {}, r.status))
    return rows, conds


# ----------------------------------------------------------------------------------- tables
def _fmt(mean: float, std: float, n: int, digits: int) -> str:
    if n == 0:
        return "-"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def table_frame(
    rows: list[Row],
    split: str,
    metrics: list[str],
    conds: list[str],
    digits: int = 3,
    flights: list[str] = (),
) -> tuple[pd.DataFrame, pd.DataFrame | None, pd.DataFrame]:
    """(Table III as text cells, Table IV as text cells or None, the numeric wide CSV frame).

    Table III: one row per method, per scene the ``mean ± std`` of each metric and n (runs or,
    for a baseline, distinct results). Table IV: the same per flight group (``flights``, the
    paper's "Always In" / "Out to In"), then per condition. The wide frame also holds each
    flight group's ``count`` (flights).
    """
    scenes = list(dict.fromkeys(r.scene for r in rows))
    labels = list(dict.fromkeys((r.method, r.kind) for r in rows))
    by = {(r.scene, r.method, r.kind): r for r in rows}

    def build(key_sets: list[tuple[str, str]]) -> pd.DataFrame:
        recs = []
        for method, kind in labels:
            rec = {"method": method, "kind": kind}
            status = []
            for scene in scenes:
                row = by.get((scene, method, kind))
                n_max = 0
                for title, key in key_sets:
                    col = f"{scene} {title}"
                    if row is None:
                        rec[col] = ""
                        continue
                    mean, std, n = row.stats(key)
                    n_max = max(n_max, n)
                    rec[col] = _fmt(mean, std, n, digits)
                    if n == 0 and key.endswith("rot_deg_rmse") and row.values:
                        rec[col] = "n/a"  # scored rows without a rotation estimate
                ncol = f"{scene} n" if len(scenes) > 1 else "n"
                rec[ncol] = "" if row is None else str(n_max)
                if row is not None and row.status != "ok":
                    status.append(row.status if len(scenes) == 1 else f"{scene}: {row.status}")
            rec["status"] = "; ".join(status) or "ok"
            recs.append(rec)
        return pd.DataFrame(recs)

    t3 = build([(METRIC_TITLES.get(m, m), f"{split}/{m}") for m in metrics])
    t4 = None
    if conds or flights:
        t4 = build(
            [
                (f"{g} {METRIC_TITLES.get(m, m)}", f"{split}/flights/{g}/{m}")
                for g in flights
                for m in metrics
            ]
            + [
                (f"{c} {METRIC_TITLES.get(m, m)}", f"{split}/cond/{c}/{m}")
                for c in conds
                for m in metrics
            ]
        )
    recs = []
    for r in rows:
        rec = {"scene": r.scene, "method": r.method, "kind": r.kind, "status": r.status}
        rec["runs"] = len(r.runs)
        rec["seeds"] = " ".join(str(x.seed) for x in r.runs if x.seed is not None)
        for key in metric_keys(split, metrics, conds, flights):
            mean, std, n = r.stats(key)
            rec[f"{key}/mean"], rec[f"{key}/std"], rec[f"{key}/n"] = mean, std, n
        rec["reason"] = (
            "; ".join(x.reason for x in r.runs if x.reason)
            if r.kind
            in (
                "failed",
                "missing",
            )
            else ""
        )
        recs.append(rec)
    return t3, t4, pd.DataFrame(recs)


def _markdown(df: pd.DataFrame) -> str:
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(str(v).replace("|", "\\|") for v in r.tolist()) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ plots
def _errors_file(run: Run, method: str, split: str, seq: str) -> Path:
    return run.path / "trajectories" / method / split / f"{seq}.errors.csv"


def _sequences(run: Run, method: str, split: str) -> list[str]:
    d = run.path / "trajectories" / method / split
    return sorted(p.name[: -len(".errors.csv")] for p in d.glob("*.errors.csv"))


def plot_methods(rows: list[Row], scene: str) -> list[tuple[str, Run, str]]:
    """(label, run, method) to plot per scene: each variant's first good run, each baseline's
    first run."""
    out = []
    for r in rows:
        if r.scene != scene or r.kind not in ("model", "baseline"):
            continue
        good = [x for x in r.runs if x.status == "ok"] if r.kind == "model" else r.runs
        if good:
            out.append((r.method, good[0], good[0].model if r.kind == "model" else r.method))
    return out


def _figure(nrows: int, ncols: int = 1, w: float = 10.0, h: float = 4.0):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w * ncols, h * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def plot_ape_box(rows: list[Row], split: str, out: Path) -> Path | None:
    """Per-frame xyz error per method (all runs of a variant pooled), one panel per scene."""
    scenes = list(dict.fromkeys(r.scene for r in rows if r.kind in ("model", "baseline")))
    data = {}
    for scene in scenes:
        for r in rows:
            if r.scene != scene or r.kind not in ("model", "baseline"):
                continue
            runs = [x for x in r.runs if x.status == "ok"] if r.kind == "model" else r.runs[:1]
            errs = []
            for run in runs:
                m = run.model if r.kind == "model" else r.method
                for seq in _sequences(run, m, split):
                    errs.append(read_errors_csv(_errors_file(run, m, split, seq))["err_xyz"])
            if errs:
                data.setdefault(scene, []).append((r.method, np.concatenate(errs)))
    if not data:
        return None
    fig, axes = _figure(len(data), h=4.5)
    for ax, (scene, items) in zip(axes[:, 0], data.items(), strict=True):
        ax.boxplot([e for _, e in items], showfliers=False)
        ax.set_xticks(range(1, len(items) + 1), [m for m, _ in items], rotation=20, ha="right")
        ax.set_ylabel("APE xyz [m]")
        ax.set_title(f"{scene} / {split}: per-frame APE (whiskers 1.5 IQR, outliers hidden)")
        ax.grid(True, axis="y", alpha=0.3)
    fig.savefig(out, dpi=110)
    return out


def _first_sequence(rows: list[Row], scene: str, split: str) -> str | None:
    for _label, run, m in plot_methods(rows, scene):
        seqs = _sequences(run, m, split)
        if seqs:
            return seqs[0]
    return None


def plot_trajectories(rows: list[Row], split: str, out: Path) -> Path | None:
    """xy of one sequence per scene: ground truth, ULS and each variant's first seed."""
    panels = []
    for scene in dict.fromkeys(r.scene for r in rows):
        seq = _first_sequence(rows, scene, split)
        if seq is None:
            continue
        lines, gt = [], None
        for label, run, m in plot_methods(rows, scene):
            kind = next(r.kind for r in rows if r.scene == scene and r.method == label)
            if kind == "baseline" and m != "uls":
                continue
            p = run.path / "trajectories" / m / split / f"{seq}.tum"
            if not p.is_file():
                continue
            lines.append((label, read_tum(p)[1]))
            g = p.with_name(f"{seq}.gt.tum")
            if gt is None and g.is_file():
                gt = read_tum(g)[1]
        if lines:
            panels.append((scene, seq, gt, lines))
    if not panels:
        return None
    fig, axes = _figure(1, len(panels), w=6.0, h=6.0)
    for ax, (scene, seq, gt, lines) in zip(axes[0], panels, strict=True):
        if gt is not None:
            ax.plot(gt[:, 0], gt[:, 1], "k-", lw=2.0, label="ground truth")
        for label, p in lines:
            style = dict(lw=0.8, alpha=0.6, color="tab:gray") if label == "uls" else dict(lw=1.2)
            ax.plot(p[:, 0], p[:, 1], label=label, **style)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(f"{scene} / {split} / {seq}")
        ax.legend(fontsize=8)
        ax.grid(True, alpha=0.3)
    fig.savefig(out, dpi=110)
    return out


def _spans(t: np.ndarray, flag: np.ndarray) -> list[tuple[float, float]]:
    """Time intervals where ``flag`` holds."""
    f = np.concatenate([[False], np.asarray(flag, bool), [False]])
    d = np.diff(f.astype(int))
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    return [(t[a], t[b]) for a, b in zip(starts, stops, strict=True)]


def plot_error_over_time(rows: list[Row], split: str, out: Path) -> Path | None:
    """xyz error vs time of one sequence per scene, anchors in range on a twin axis, shaded
    outside-hull (grey) and missing-anchor (red) periods."""
    panels = []
    for scene in dict.fromkeys(r.scene for r in rows):
        seq = _first_sequence(rows, scene, split)
        if seq is None:
            continue
        lines, labels = [], None
        for label, run, m in plot_methods(rows, scene):
            p = _errors_file(run, m, split, seq)
            if not p.is_file():
                continue
            df = read_errors_csv(p)
            lines.append((label, df))
            if labels is None and "num_anchors" in df:
                labels = df
        if lines:
            panels.append((scene, seq, lines, labels))
    if not panels:
        return None
    fig, axes = _figure(len(panels), w=12.0, h=4.0)
    for ax, (scene, seq, lines, labels) in zip(axes[:, 0], panels, strict=True):
        if labels is not None:
            t = labels["t"].to_numpy()
            shaded = []
            for col, color, name in (
                ("inside_hull", "0.6", "outside hull"),
                ("missing_window", "tab:red", "missing-anchor window"),
            ):
                if col not in labels:
                    continue
                flag = labels[col].fillna(1 if col == "inside_hull" else 0).to_numpy(int)
                flag = flag == 0 if col == "inside_hull" else flag == 1
                for i, (a, b) in enumerate(_spans(t, flag)):
                    ax.axvspan(a, b, color=color, alpha=0.15, lw=0, label=None if i else name)
                    shaded.append(name)
            tw = ax.twinx()
            tw.step(
                t,
                labels["num_anchors"].astype(float),
                "k:",
                lw=0.8,
                where="post",
                label="anchors in range",
            )
            tw.set_ylabel("anchors in range")
            tw.set_ylim(bottom=0)
        for label, df in lines:
            ax.plot(df["t"], df["err_xyz"], lw=1.0, label=label)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("APE xyz [m]")
        ax.set_ylim(bottom=0)
        ax.set_title(f"{scene} / {split} / {seq}")
        handles, names = ax.get_legend_handles_labels()
        if labels is not None:
            h2, n2 = tw.get_legend_handles_labels()
            handles, names = handles + h2, names + n2
        ax.legend(handles, names, fontsize=8, loc="upper left")
        ax.grid(True, alpha=0.3)
    fig.savefig(out, dpi=110)
    return out


# ----------------------------------------------------------------------------------- report
@dataclass
class Report:
    runs: list[Run]
    rows: list[Row]
    conditions: list[str]
    table3: pd.DataFrame
    table4: pd.DataFrame | None
    wide: pd.DataFrame
    files: dict[str, Path]
    flights: list[str] = field(default_factory=list)  # flight groups in Table IV


def compare(
    paths: list[str | Path],
    out: str | Path,
    split: str = "test",
    metrics: tuple[str, ...] = ("ape_xy_rmse", "ape_xyz_rmse"),
    plots: bool = True,
    digits: int = 3,
) -> Report:
    """Find the runs under ``paths``, aggregate them and write the tables and plots to ``out``.

    Raises:
        FileNotFoundError: a path does not exist, or no run directory is found under them.
    """
    dirs = find_runs(paths)
    if not dirs:
        raise FileNotFoundError(
            f"no run directory (with {' or '.join(RUN_MARKERS)}) under {[str(p) for p in paths]}"
        )
    runs = [read_run(d, split) for d in dirs]
    common = drop_common_overrides(runs)
    rows, conds = aggregate(runs, split, list(metrics))
    flights = present_flight_groups(runs, split)
    t3, t4, wide = table_frame(rows, split, list(metrics), conds, digits, flights)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {"csv": out / "compare.csv", "md": out / "compare.md"}
    wide.to_csv(files["csv"], index=False)
    if plots:
        for name, fn in (
            ("ape_box", plot_ape_box),
            ("trajectories", plot_trajectories),
            ("error_over_time", plot_error_over_time),
        ):
            p = fn(rows, split, out / f"{name}.png")
            if p is not None:
                files[name] = p
    base = Path(os.path.commonpath([str(Path(p).resolve()) for p in paths]))
    md = _report_markdown(runs, t3, t4, split, list(metrics), files, base, common)
    files["md"].write_text(md)
    return Report(runs, rows, conds, t3, t4, wide, files, flights)


def _report_markdown(runs, t3, t4, split, metrics, files, base: Path, common) -> str:
    names = ", ".join(METRIC_TITLES.get(m, m) for m in metrics)
    parts = [
        f"# Comparison of {len(runs)} run(s) in {os.path.relpath(base)}, split `{split}`",
        "",
        f"APE RMSE [m] ({names}), no alignment: mean ± sample std over the runs (seeds) of each "
        "variant; n counts runs, and for a baseline its distinct results (a deterministic "
        "baseline gives one).",
        "",
        "Overrides of every run: " + (" ".join(f"`{o}`" for o in common) or "none") + ".",
        "",
        "## Table III: all frames",
        "",
        _markdown(t3),
    ]
    if t4 is not None:
        parts += [
            "",
            "## Table IV: per flight group and per condition",
            "",
            "By flight (all labelled frames of the flights of the group): `always_inside`: "
            "every frame inside the anchors' convex hull (the paper's *Always In*); "
            "`outside_to_inside`: starts outside, flies in (*Out to In*); "
            "`inside_to_outside`: starts inside, leaves; `always_outside`: never inside. "
            "By frame: `inside_hull` / `outside_hull`: body inside / outside the hull; "
            "`normal` / `missing`: outside / inside a missing-anchor window.",
            "",
            _markdown(t4),
        ]
    parts += [
        "",
        "## Runs",
        "",
        "| run | scene | variant | seed | status |",
        "|---|---|---|---|---|",
    ]
    for r in runs:
        rel = _rel(r.path, base)
        status = r.status if not r.reason else f"{r.status}: {r.reason}"
        parts.append(f"| {rel} | {r.scene} | {r.variant} | {r.seed} | {status} |")
    pngs = [k for k in ("ape_box", "trajectories", "error_over_time") if k in files]
    if pngs:
        parts += ["", "## Plots", ""]
        parts += [f"![{k}]({files[k].name})" for k in pngs]
    return "\n".join(parts) + "\n"


def _rel(p: Path, base: Path) -> str:
    try:
        return str(p.resolve().relative_to(base.resolve()))
    except ValueError:
        return str(p)


def print_report(report: Report) -> None:
    """Table III (and IV) on the console (rich)."""
    from rich.console import Console
    from rich.table import Table

    console = Console(width=160)
    for title, df in (("Table III", report.table3), ("Table IV", report.table4)):
        if df is None:
            continue
        table = Table(title=f"{title}: APE RMSE \\[m], mean ± std over seeds")
        for c in df.columns:
            table.add_column(
                str(c), justify="left" if c in ("method", "kind", "status") else "right"
            )
        for _, r in df.iterrows():
            style = "red" if r["kind"] in ("failed", "missing") else None
            table.add_row(*[str(v) for v in r.tolist()], style=style)
        console.print(table)
