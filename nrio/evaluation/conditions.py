"""Per-frame condition labels of simulated sequences and the per-frame error files.

A simulated sequence directory holds ``labels.csv`` (`nrio.sim.labels`): per range step whether
the body is inside the anchors' convex hull, inside a scripted anchor-loss window, and how many
anchors are in range. The evaluation pools the errors of the frames of each condition
(`CONDITIONS`) into ``<method>/<split>/cond/<condition>/<metric>``, groups the flights
(sequences) by where their frames lie against the hull (`flight_group`, `FLIGHT_GROUPS`: the
paper's "Always In" / "Out to In") and pools the frames of each group's flights into
``<method>/<split>/flights/<group>/<metric>``, and writes per-frame errors next to the TUM files
(``<seq>.errors.csv``) for plots of error over time.

The generic reader does not keep a sequence's directory, so `labels_for` looks for it:
``data_root/<sequence>`` when the caller passes the dataset root, else the simulator's cache
(``$NRIO_CACHE_DIR/sim/<hash>/<sequence>``, from the ``sim`` block of meta.yaml). A sliced
sequence (``test_000[0.5:]``) uses the labels of its steps, matched by time stamp.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from nrio.data.errors import DataFormatError
from nrio.data.folder import find_file
from nrio.data.sequence import Sequence

# Condition name -> frames (rows of the aligned labels) that belong to it.
CONDITIONS: dict[str, Callable[[pd.DataFrame], np.ndarray]] = {
    "inside_hull": lambda lab: lab["inside_hull"].to_numpy(bool),
    "outside_hull": lambda lab: ~lab["inside_hull"].to_numpy(bool),
    "normal": lambda lab: ~lab["missing_window"].to_numpy(bool),
    "missing": lambda lab: lab["missing_window"].to_numpy(bool),
}
# Flight groups of `flight_group`, in the order of the tables (the paper's "Always In" and
# "Out to In" first).
FLIGHT_GROUPS = ("always_inside", "outside_to_inside", "inside_to_outside", "always_outside")
# Label columns copied into the per-frame error files.
LABEL_COLUMNS = ("num_anchors", "inside_hull", "missing_window", "few_anchors")
ERROR_COLUMNS = ("xy", "xyz", "z", "rot_deg")
TIME_TOL = 1e-6  # s: a label row belongs to a frame when their time stamps agree this well
LABEL_HOLD_S = 0.25  # s: else the latest row at most this old (steps resampled from ranges)

_SLICE = re.compile(r"\[[^\[\]]*\]$")


def base_name(name: str) -> str:
    """The sequence directory of a (possibly sliced) sequence name: ``fast[0:0.85]`` -> fast."""
    return _SLICE.sub("", name)


def labels_dir(seq: Sequence, data_root: str | Path | None = None) -> Path | None:
    """The directory holding the sequence's ``labels.csv``, or None if there is none."""
    name = base_name(seq.name)
    candidates = []
    if data_root is not None:
        candidates.append(Path(data_root) / name)
    sim = seq.meta.extra.get("sim") if isinstance(seq.meta.extra, dict) else None
    if isinstance(sim, dict) and sim.get("hash"):
        from nrio.sim.generate import default_cache_root  # lazy: keeps nrio.sim optional here

        candidates.append(default_cache_root() / str(sim["hash"]) / name)
    for d in candidates:
        if find_file(d, "labels") is not None:
            return d
    return None


def labels_for(seq: Sequence, data_root: str | Path | None = None) -> pd.DataFrame | None:
    """The per-step labels of a simulated sequence (`nrio.sim.labels.read_labels`), or None."""
    d = labels_dir(seq, data_root)
    if d is None:
        return None
    from nrio.sim.labels import read_labels

    try:
        return read_labels(d)
    except DataFormatError as e:  # bad labels cost the condition metrics, not the evaluation
        warnings.warn(f"ignoring the condition labels of {seq.name!r}: {e}", stacklevel=2)
        return None


def align_labels(labels: pd.DataFrame, t: np.ndarray) -> tuple[pd.DataFrame, np.ndarray]:
    """Label rows at the frame times ``t``: the row of the same time stamp, else (steps
    assembled from asynchronous ranges, ``data.resample_hz``) the latest row at most
    `LABEL_HOLD_S` before the frame, the body's condition at the last stored step.

    Returns:
        (labels with one row per frame, filled with the first row where unmatched; a bool array
        of the frames that have a label)
    """
    lt = labels["t"].to_numpy(np.float64)
    order = np.argsort(lt, kind="stable")
    lt = lt[order]
    i = np.clip(np.searchsorted(lt, t), 0, len(lt) - 1)
    j = np.clip(i - 1, 0, len(lt) - 1)
    nearest = np.where(np.abs(lt[j] - t) < np.abs(lt[i] - t), j, i)
    found = np.abs(lt[nearest] - t) <= TIME_TOL
    before = np.clip(np.searchsorted(lt, t + TIME_TOL, side="right") - 1, 0, len(lt) - 1)
    held = ~found & (lt[before] <= t + TIME_TOL) & (t - lt[before] <= LABEL_HOLD_S)
    pick = np.where(held, before, nearest)
    rows = labels.iloc[order[pick]].reset_index(drop=True)
    return rows, found | held


def condition_masks(aligned: pd.DataFrame, found: np.ndarray) -> dict[str, np.ndarray]:
    """Frames of each condition of `CONDITIONS` (only frames with a label count)."""
    return {c: fn(aligned) & found for c, fn in CONDITIONS.items()}


def flight_group(aligned: pd.DataFrame, found: np.ndarray) -> str | None:
    """The group of `FLIGHT_GROUPS` of one flight (a sequence, or a slice of one), from the
    ``inside_hull`` labels of its labelled frames (``found``; the frames scored, at the times of
    the estimate, as in `align_labels`), in time order:

    - ``always_inside``: every labelled frame inside the hull (the paper's "Always In");
    - ``outside_to_inside``: the first labelled frame outside the hull and at least one frame
      inside it (the paper's "Out to In": starts outside, flies in; it may leave again);
    - ``inside_to_outside``: the first labelled frame inside and at least one frame outside
      (starts inside, leaves the hull; it may come back);
    - ``always_outside``: no labelled frame inside the hull.

    Returns None for a flight without any labelled frame: it belongs to no group.
    """
    inside = aligned["inside_hull"].to_numpy(bool)[np.asarray(found, bool)]
    if len(inside) == 0:
        return None
    if inside.all():
        return "always_inside"
    if not inside.any():
        return "always_outside"
    return "inside_to_outside" if inside[0] else "outside_to_inside"


def errors_frame(
    t: np.ndarray,
    errors: dict[str, np.ndarray],
    valid: np.ndarray,
    labels: pd.DataFrame | None = None,
    found: np.ndarray | None = None,
) -> pd.DataFrame:
    """The per-frame error table: t, err_xy, err_xyz, err_z, err_rot_deg, valid [, labels]."""
    df = pd.DataFrame({"t": np.asarray(t, np.float64).round(6)})
    for k in ERROR_COLUMNS:
        df[f"err_{k}"] = np.asarray(errors[k], np.float64).round(6)
    df["valid"] = np.asarray(valid, bool).astype("int8")
    if labels is not None:
        found = np.ones(len(df), bool) if found is None else found
        for c in LABEL_COLUMNS:
            if c not in labels:
                continue
            col = pd.array(labels[c].to_numpy().astype("int64"), dtype="Int64")
            col[~found] = pd.NA
            df[c] = col
    return df


def write_errors_csv(path: str | Path, df: pd.DataFrame) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    df.to_csv(tmp, index=False)
    tmp.replace(path)
    return path


def read_errors_csv(path: str | Path) -> pd.DataFrame:
    """A ``<seq>.errors.csv`` file: label columns as nullable integers, ``valid`` as bool."""
    df = pd.read_csv(path)
    df["valid"] = df["valid"].astype(bool)
    for c in LABEL_COLUMNS:
        if c in df:
            df[c] = df[c].astype("Int64")
    return df


def recovery_times(
    t: np.ndarray,
    err: np.ndarray,
    missing: np.ndarray,
    reference: float,
    window_s: float = 1.0,
    factor: float = 1.5,
    or_before: bool = False,
) -> list[float]:
    """Seconds each missing-anchor window takes to recover after the anchors return.

    Recovery is the first time, from the window's end on, at which the trailing ``window_s``
    mean of ``err`` is back within ``factor`` × ``reference`` (the normal-condition RMSE of the
    same sequence); 0 if it never left. A window that does not recover before the sequence
    ends counts the remaining time. Windows ending with the sequence are not counted.

    ``or_before``: the bar is the larger of that and the trailing mean just before the window
    began (the error the anchors' return can be asked to restore): a window entered with an
    error already above ``factor`` × ``reference`` is not charged for it.
    """
    t, err, missing = np.asarray(t), np.asarray(err, float), np.asarray(missing, bool)
    if len(t) == 0 or not missing.any():
        return []
    # trailing mean over window_s, by cumulative sums
    csum = np.concatenate([[0.0], np.cumsum(err)])
    start = np.searchsorted(t, t - window_s, side="left")
    idx = np.arange(len(t))
    trailing = (csum[idx + 1] - csum[start]) / (idx + 1 - start)
    ends = np.flatnonzero(missing[:-1] & ~missing[1:]) + 1  # first frame after each window
    starts = np.flatnonzero(~missing[:-1] & missing[1:]) + 1  # first frame of each window
    out = []
    for e in ends:
        bar = factor * reference
        before = starts[starts < e]
        if or_before and len(before):
            bar = max(bar, float(trailing[before[-1] - 1]))
        ok = np.flatnonzero(trailing[e:] <= bar)
        out.append(float(t[e + ok[0]] - t[e]) if len(ok) else float(t[-1] - t[e]))
    return out
