"""The simulator's extra files in a sequence directory (the generic reader ignores them).

- ``labels.csv``: one row per range step: ``t``, ``inside_hull`` (body xy inside the xy convex
  hull of the anchors within range), ``missing_window`` (a scripted anchor-loss window),
  ``few_anchors`` (its sub-window with only one or two anchors left), ``num_anchors`` (anchors
  with at least one valid range), ``num_ranges``, ``num_nlos`` and ``num_multipath`` (valid
  ranges with a blocked line of sight / a multipath excursion).
- ``range_labels.csv``: one row per valid range, in the order of ranges.csv: ``t``, ``tag_id``,
  ``anchor_id``, ``true_range`` (m), ``nlos``, ``multipath`` (0/1).
  With round-robin ranging each step holds one range: ``num_anchors`` then counts the anchors
  with a valid range among the last round of exchanges (one per tag-anchor pair), up to and
  including the step. `labels_at` gives the labels at other times (e.g. resampled steps).
- ``imu_bias.csv``: the true IMU biases in imu.csv: ``t, bax, bay, baz, bwx, bwy, bwz``.
- the dataset root holds ``splits.yaml`` (sequence names per split, seed, config hash) and
  ``scene.yaml`` (the resolved scene config).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from nrio.data.errors import DataFormatError
from nrio.data.folder import find_file, read_table

LABEL_COLUMNS = [
    "t",
    "inside_hull",
    "missing_window",
    "few_anchors",
    "num_anchors",
    "num_ranges",
    "num_nlos",
    "num_multipath",
]
BOOL_LABELS = ("inside_hull", "missing_window", "few_anchors")
RANGE_LABEL_COLUMNS = ["t", "tag_id", "anchor_id", "true_range", "nlos", "multipath"]
IMU_BIAS_COLUMNS = ["t", "bax", "bay", "baz", "bwx", "bwy", "bwz"]


def write_table(df: pd.DataFrame, seq_dir: Path, stem: str, compress: bool = False) -> Path:
    """Write one CSV atomically (``stem.csv`` or ``stem.csv.gz``)."""
    ext = ".csv.gz" if compress else ".csv"
    path = Path(seq_dir) / f"{stem}{ext}"
    tmp = Path(seq_dir) / f".{stem}{ext}.tmp"
    out = df.copy()
    for c in out.columns:
        if out[c].dtype == bool:
            out[c] = out[c].astype("int8")
    out.to_csv(tmp, index=False, compression="gzip" if compress else None)
    os.replace(tmp, path)
    return path


def _read(seq_dir, stem: str, columns: list[str], ids=()) -> pd.DataFrame:
    path = find_file(Path(seq_dir), stem)
    if path is None:
        raise DataFormatError(Path(seq_dir) / f"{stem}.csv", "simulator file not found")
    return read_table(path, columns, id_columns=ids)


def read_labels(seq_dir: str | Path) -> pd.DataFrame:
    """Per-step labels of a simulated sequence (``labels.csv``), boolean columns as bool."""
    df = _read(seq_dir, "labels", LABEL_COLUMNS)
    for c in BOOL_LABELS:
        df[c] = df[c].astype(bool)
    return df


def labels_at(labels: pd.DataFrame, t: np.ndarray) -> pd.DataFrame:
    """The labels at times ``t``: for each, the latest label row at or before it (the first
    row before the first label), with ``t`` replaced by the times asked for.

    For steps that are not the stored ones, e.g. steps resampled from round-robin ranges
    (``data.resample_hz``): a step at ``t`` holds the ranges measured up to ``t``, and the
    body's condition then is that of the latest stored step.
    """
    t = np.asarray(t, dtype=np.float64)
    lt = labels["t"].to_numpy(np.float64)
    k = np.clip(np.searchsorted(lt, t + 1e-9, side="right") - 1, 0, len(lt) - 1)
    out = labels.iloc[k].reset_index(drop=True)
    out["t"] = t
    return out


def read_range_labels(seq_dir: str | Path) -> pd.DataFrame:
    """Per-range labels (``range_labels.csv``): true range and NLOS / multipath flags."""
    df = _read(seq_dir, "range_labels", RANGE_LABEL_COLUMNS, ids=("tag_id", "anchor_id"))
    for c in ("nlos", "multipath"):
        df[c] = df[c].astype(bool)
    return df


def read_imu_bias(seq_dir: str | Path) -> pd.DataFrame:
    """True IMU biases (``imu_bias.csv``) at the IMU sample times."""
    return _read(seq_dir, "imu_bias", IMU_BIAS_COLUMNS)


def read_splits(root: str | Path) -> dict:
    """``splits.yaml`` of a simulated dataset: ``train``/``val``/``test`` names, seed, hash."""
    path = Path(root) / "splits.yaml"
    if not path.is_file():
        raise DataFormatError(path, "not a simulated dataset (no splits.yaml)")
    return yaml.safe_load(path.read_text())
