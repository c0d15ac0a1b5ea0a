"""Importer of the planar UWB dataset of CUHK-SZ (Jiang et al., ICRA 2023; MIT licence).

Reads the dataset's ``aligned/`` CSVs (UWB and motion capture sharing one timestamp per row)
and writes one generic-format sequence per track (fast, mid, slow). Geometry is from the
dataset's README. Ranges stay raw (not bias-calibrated), as in the paper.

A range cell of 0 (or empty/NaN) means "no measurement" in the original files and becomes an
absent measurement; negative, non-finite and implausible (> 1 km) values are dropped too. Every
such cell is counted, by reason, in the `DataReport` logged for each track.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nrio.data.errors import DataFormatError
from nrio.data.folder import MAX_PLAUSIBLE_RANGE, _check_times, read_table, write_sequence
from nrio.data.report import DataReport
from nrio.data.sequence import Meta, Sequence
from nrio.geometry.poses import yaw_to_quat

TRACKS = ("fast", "mid", "slow")
TAGS_B = np.array(
    [[-0.0689, -0.1423, 0.0011], [-0.0750, 0.1402, 0.0016], [0.2034, 0.1451, -0.0008]]
)
ANCHORS_W = np.array(
    [
        [-3.4203, 3.0053, 1.0442],
        [0.0016, 3.0110, 1.0446],
        [3.6056, 2.9795, 1.0463],
        [3.6011, -0.0008, 1.0422],
        [3.5674, -3.0087, 1.0443],
        [-0.0072, -2.9652, 1.0444],
        [-3.4673, -2.9587, 1.0445],
        [-3.4858, -0.0098, 1.0457],
    ]
)
BODY_HEIGHT = 0.964  # z of the body origin in W (raw motion-capture files)
SECONDS_PER_DAY = 86400.0


def load_track(src: str | Path, track: str) -> Sequence:
    """One track (``fast``, ``mid`` or ``slow``) of the dataset directory ``src``."""
    seq, report = load_track_report(src, track)
    report.log()
    return seq


def load_track_report(src: str | Path, track: str) -> tuple[Sequence, DataReport]:
    """`load_track` without logging: the sequence and its `DataReport`."""
    aligned = Path(src) / "aligned"
    uwb_path = aligned / f"UWB_dynamic_exp_{track}.csv"
    mc_path = aligned / f"motion_capture_dynamic_exp_{track}.csv"
    M, A = len(TAGS_B), len(ANCHORS_W)
    range_cols = [f"t{i}_a{j}" for i in range(M) for j in range(A)]  # tag-major
    for p in (uwb_path, mc_path):
        if not p.is_file():
            raise DataFormatError(p, "file not found (is SRC the dataset's root folder?)")
    uwb = read_table(uwb_path, ["datenum", *range_cols], nonfinite_ok=tuple(range_cols))
    mc = read_table(mc_path, ["datenum", "x", "y", "yaw_deg"])
    if len(uwb) != len(mc) or not np.array_equal(uwb["datenum"].values, mc["datenum"].values):
        raise DataFormatError(
            mc_path, f"timestamps do not match those of {uwb_path.name} row by row"
        )
    day = uwb["datenum"].to_numpy()
    # datenum resolves ~1e-5 s; round so that the written times are exact decimals.
    t = np.round((day - day[0]) * SECONDS_PER_DAY, 5)
    _check_times(uwb_path, t, strict=True)
    # [T, M*A], one row per file line; rounded as written (a 1e-7 m range is a 0)
    raw = np.round(uwb[range_cols].to_numpy(dtype=np.float64), 6)
    report = DataReport(source=str(uwb_path), range_rows=int(raw.size))
    finite = np.isfinite(raw)
    for bad, what in (
        (raw == 0, "zero range (no measurement)"),
        (np.isnan(raw), "missing range value (NaN or empty)"),
        (np.isinf(raw), "non-finite range"),
        (finite & (raw < 0), "negative range"),
        (finite & (raw > MAX_PLAUSIBLE_RANGE), f"implausible range (> {MAX_PLAUSIBLE_RANGE:g} m)"),
    ):
        n = int(bad.sum())
        if n:
            report.dropped[what] = n
            report.first_line[what] = int(np.argmax(bad.any(axis=1))) + 2  # the file line
    valid = finite & (raw > 0) & (raw <= MAX_PLAUSIBLE_RANGE)
    ranges = np.where(valid, raw, 0.0).reshape(-1, M, A)
    mask = valid.reshape(-1, M, A)
    report.steps, report.measurements = len(t), int(mask.sum())
    report.gt_samples = len(t)
    yaw = np.deg2rad(mc["yaw_deg"].to_numpy())
    gt = np.concatenate(
        [mc[["x", "y"]].to_numpy(), np.full((len(t), 1), BODY_HEIGHT), yaw_to_quat(yaw)], axis=1
    )
    seq = Sequence(
        name=track,
        anchor_ids=[str(j) for j in range(A)],
        anchors_w=ANCHORS_W,
        tag_ids=[str(i) for i in range(M)],
        tags_b=TAGS_B,
        t=t,
        ranges=ranges,
        mask=mask,
        gt_t=t.copy(),
        gt=gt,
        meta=Meta(
            planar=True,
            height=BODY_HEIGHT,
            extra={
                "source": "Planar UWB dataset, CUHK-SZ (H. Jiang et al., ICRA 2023), MIT License",
                "track": track,
            },
        ),
    )
    report.check_anchors(ANCHORS_W, planar=True)
    return seq, report


def import_dataset(src: str | Path, dst: str | Path, compress: bool = True) -> list[Path]:
    """Convert all three tracks into ``dst/<track>/`` and copy the licence beside them."""
    src, dst = Path(src), Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    out = [write_sequence(load_track(src, tr), dst / tr, compress=compress) for tr in TRACKS]
    lic = src / "LICENSE"
    if lic.is_file():
        (dst / "LICENSE").write_text(lic.read_text())
    return out
