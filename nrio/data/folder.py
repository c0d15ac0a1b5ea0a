"""Reader and writer of the generic on-disk format (docs/data_format.md).

A sequence is a directory with anchors.csv, tags.csv, ranges.csv and optionally imu.csv,
groundtruth.csv and meta.yaml (any CSV may also be gzipped: ``ranges.csv.gz``). A dataset is a
directory of sequence directories. Every problem found is raised as a `DataFormatError` that
names the file, the line and the column; with ``on_invalid="drop"`` invalid range values
(NaN/inf, negative, zero, implausible) and duplicated measurements are dropped instead, and
counted in the `DataReport` logged at load. Parsed sequences are cached as ``.npz`` (keyed by
the files' sizes and modification times) so that a large sequence loads in milliseconds the
second time.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import yaml
from scipy.spatial.transform import Rotation

from nrio.data.errors import DataFormatError, plain
from nrio.data.report import DataReport
from nrio.data.sequence import Meta, Sequence
from nrio.data.steps import check_options, resample, step_fill

log = logging.getLogger("nrio.data")

CACHE_VERSION = 3
ANCHOR_COLUMNS = ["anchor_id", "x", "y", "z"]
TAG_COLUMNS = ["tag_id", "x", "y", "z"]
RANGE_COLUMNS = ["t", "tag_id", "anchor_id", "range"]
IMU_COLUMNS = ["t", "ax", "ay", "az", "wx", "wy", "wz"]
GT_COLUMNS = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"]
FILES = ("anchors", "tags", "ranges", "imu", "groundtruth")
MAX_PLAUSIBLE_RANGE = 1000.0  # metres: UWB two-way ranging never reaches this far
ON_INVALID = ("error", "drop")
GT_COVER_TOL = 1e-6  # seconds: ground truth must span the range steps (as interpolation needs)


# --------------------------------------------------------------------------- reading
def find_file(seq_dir: Path, stem: str) -> Path | None:
    """The path of ``stem.csv`` or ``stem.csv.gz`` in ``seq_dir``, or None."""
    for suffix in (".csv", ".csv.gz"):
        p = seq_dir / f"{stem}{suffix}"
        if p.is_file():
            return p
    return None


def read_table(
    path: Path,
    columns: list[str],
    id_columns: tuple[str, ...] = (),
    nonfinite_ok: tuple[str, ...] = (),
) -> pd.DataFrame:
    """Read one CSV, checking the header, emptiness and that numeric columns are numeric.

    Args:
        id_columns: columns read as stripped, non-empty strings.
        nonfinite_ok: numeric columns that may hold NaN/inf/empty cells (the caller deals with
            them); every other numeric value must be finite.
    """
    try:
        df = pd.read_csv(
            path, dtype={c: str for c in id_columns}, skipinitialspace=True, skip_blank_lines=False
        )
    except pd.errors.EmptyDataError:
        raise DataFormatError(path, "file is empty (expected a header line)") from None
    except (pd.errors.ParserError, UnicodeDecodeError) as e:
        raise DataFormatError(path, f"cannot parse as CSV: {e}") from None
    df.columns = [str(c).strip() for c in df.columns]
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise DataFormatError(
            path, f"missing column(s) {missing}; header has {list(df.columns)}, expected {columns}"
        )
    extra = [c for c in df.columns if c not in columns]
    if extra:
        warnings.warn(f"{path}: ignoring extra column(s) {extra}", stacklevel=3)
    df = df[columns].copy()
    if len(df) == 0:
        raise DataFormatError(path, "file has a header but no rows")
    for c in columns:
        col = df[c]
        if c in id_columns:
            # Strip the few distinct ids, not every row (hundreds of thousands of them).
            codes, uniq = pd.factorize(col)
            stripped = np.array([str(u).strip() for u in uniq] + [""], dtype=object)
            bad = stripped[codes] == ""  # code -1 (missing) picks the trailing ""
            if bad.any():
                raise DataFormatError(path, "empty id", line=_line(bad), column=c)
            df[c] = stripped[codes]
            continue
        if not pd.api.types.is_numeric_dtype(col):
            num = pd.to_numeric(col, errors="coerce")
            bad = num.isna() & col.notna()
            if c in nonfinite_ok:  # "inf", "nan" spelled out are numbers too
                bad &= ~col.astype(str).str.strip().str.lower().isin(_NONFINITE_WORDS)
            if bad.any():
                raise DataFormatError(
                    path, f"non-numeric value {col[bad].iloc[0]!r}", line=_line(bad), column=c
                )
            df[c] = col = num
        if c in nonfinite_ok:
            continue
        values = col.to_numpy(dtype=np.float64)
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.argmax(bad))
            what = "missing value" if np.isnan(values[i]) else f"non-finite value {values[i]}"
            raise DataFormatError(path, what, line=i + 2, column=c)
    return df


_NONFINITE_WORDS = {"nan", "inf", "-inf", "+inf", "infinity", "-infinity", ""}


def _line(bad) -> int:
    """File line (header = 1) of the first True entry of a boolean Series/array."""
    return int(np.argmax(np.asarray(bad))) + 2


def _read_points(path: Path, id_col: str, columns: list[str]) -> tuple[list[str], np.ndarray]:
    df = read_table(path, columns, id_columns=(id_col,))
    ids = df[id_col].tolist()
    dup = df[id_col].duplicated()
    if dup.any():
        raise DataFormatError(path, f"duplicated id {ids[_line(dup) - 2]!r}", _line(dup), id_col)
    return ids, df[["x", "y", "z"]].to_numpy(dtype=np.float64, copy=True)


def _check_times(path: Path, t: np.ndarray, strict: bool) -> None:
    d = np.diff(t)
    bad = d <= 0 if strict else d < 0
    if bad.any():
        i = int(np.argmax(bad)) + 1
        kind = "not increasing" if strict else "decreasing"
        raise DataFormatError(
            path,
            f"timestamps {kind}: t={plain(t[i], 6)} after t={plain(t[i - 1], 6)}",
            line=i + 2,
            column="t",
        )


def _read_ranges(
    path: Path,
    tag_ids: list[str],
    anchor_ids: list[str],
    on_invalid: str = "error",
    report: DataReport | None = None,
):
    report = report if report is not None else DataReport()
    drop = on_invalid == "drop"
    df = read_table(
        path, RANGE_COLUMNS, id_columns=("tag_id", "anchor_id"), nonfinite_ok=("range",)
    )
    t = df["t"].to_numpy(dtype=np.float64)
    _check_times(path, t, strict=False)
    tag_idx = _index_ids(path, df["tag_id"], tag_ids, "tag_id", "tags")
    anc_idx = _index_ids(path, df["anchor_id"], anchor_ids, "anchor_id", "anchors")
    r = df["range"].to_numpy(dtype=np.float64)
    report.range_rows = len(r)
    keep = np.ones(len(r), dtype=bool)
    for bad, what in invalid_ranges(r, "omit the row when there is no measurement"):
        if bad.any():
            if not drop:
                i = int(np.argmax(bad))
                raise DataFormatError(path, f"{what}: {float(r[i])!r}", line=i + 2, column="range")
            report.drop(what, bad)
            keep &= ~bad
    steps, k = np.unique(t[keep], return_inverse=True)
    flat = (k * len(tag_ids) + tag_idx[keep]) * len(anchor_ids) + anc_idx[keep]
    order = np.argsort(flat, kind="stable")
    dup = np.zeros(len(flat), dtype=bool)
    dup[order[1:]] = flat[order[1:]] == flat[order[:-1]]  # all but the first of each
    if dup.any():
        rows = np.flatnonzero(keep)
        if not drop:
            i = int(rows[np.argmax(dup)])
            raise DataFormatError(
                path,
                f"duplicated measurement (t={plain(t[i], 6)}, tag {df['tag_id'].iloc[i]!r}, "
                f"anchor {df['anchor_id'].iloc[i]!r})",
                line=i + 2,
            )
        bad_rows = np.zeros(len(r), dtype=bool)
        bad_rows[rows[dup]] = True
        report.drop("duplicated measurement (kept the first)", bad_rows)
        flat = flat[~dup]
        r_keep = r[keep][~dup]
    else:
        r_keep = r[keep]
    if len(r_keep) == 0:
        raise DataFormatError(
            path, f"no valid range left: all {len(r)} rows dropped ({report.dropped})"
        )
    # Steps come from the kept rows only: a step whose rows were all dropped is no step.
    shape = (len(steps), len(tag_ids), len(anchor_ids))
    ranges = np.zeros(shape)
    mask = np.zeros(shape, dtype=bool)
    ranges.reshape(-1)[flat] = r_keep
    mask.reshape(-1)[flat] = True
    report.steps, report.measurements = len(steps), len(r_keep)
    return steps, ranges, mask


def invalid_ranges(r: np.ndarray, zero_hint: str) -> list[tuple[np.ndarray, str]]:
    """(rows, reason) of every kind of invalid range value in ``r``: NaN, infinite, negative,
    zero (``zero_hint`` says what a zero means in the source) and implausible (> 1 km)."""
    finite = np.isfinite(r)
    return [
        (np.isnan(r), "missing range value (NaN or empty)"),
        (np.isinf(r), "non-finite range"),
        (finite & (r < 0), "negative range"),
        (r == 0, f"zero range ({zero_hint})"),
        (finite & (r > MAX_PLAUSIBLE_RANGE), f"implausible range (> {MAX_PLAUSIBLE_RANGE:g} m)"),
    ]


def _index_ids(path: Path, col: pd.Series, ids: list[str], column: str, table: str) -> np.ndarray:
    codes, uniq = pd.factorize(col)  # a handful of distinct ids: look those up, not every row
    lookup = {a: i for i, a in enumerate(ids)}
    lut = np.array([lookup.get(u, -1) for u in uniq] + [-1], dtype=np.int64)
    idx = lut[codes]
    bad = idx < 0
    if bad.any():
        raise DataFormatError(
            path,
            f"unknown {column} {col.iloc[int(np.argmax(bad))]!r} (not in {table}.csv: {ids})",
            line=_line(bad),
            column=column,
        )
    return idx


CORRECTIONS = ("gt_time_offset", "imu_time_offset", "imu_rotation")


def _read_meta(seq_dir: Path) -> tuple[Meta, dict]:
    """The sequence's `Meta` and the corrections meta.yaml asks to apply on load
    (`CORRECTIONS`: seconds added to the ground truth's / IMU's times, the IMU's rotation in
    the body frame as a unit quaternion x y z w)."""
    path = seq_dir / "meta.yaml"
    if not path.is_file():
        return Meta(), {}
    try:
        d = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise DataFormatError(path, f"invalid YAML: {e}") from None
    if not isinstance(d, dict):
        raise DataFormatError(path, "expected a mapping of keys to values")
    if "planar" in d and not isinstance(d["planar"], bool):
        raise DataFormatError(path, f"key 'planar' must be true or false, got {d['planar']!r}")
    if d.get("planar") and not isinstance(d.get("height"), (int, float)):
        raise DataFormatError(path, "key 'height' (a number, metres) is required when planar")
    fix = {k: d.pop(k) for k in CORRECTIONS if k in d and d[k] is not None}
    for k in ("gt_time_offset", "imu_time_offset"):
        v = fix.get(k)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise DataFormatError(path, f"key {k!r} must be a number of seconds, got {v!r}")
    q = fix.get("imu_rotation")
    if q is not None:
        ok = isinstance(q, list) and len(q) == 4
        ok = ok and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in q)
        if not ok or abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
            raise DataFormatError(
                path, f"key 'imu_rotation' must be a unit quaternion [qx, qy, qz, qw], got {q!r}"
            )
        fix["imu_rotation"] = [float(x) for x in np.asarray(q, float) / np.linalg.norm(q)]
    try:
        return Meta.from_dict(d), fix
    except ValueError as e:
        raise DataFormatError(path, str(e)) from None


def _parse_sequence(
    seq_dir: Path, name: str, on_invalid: str = "error"
) -> tuple[Sequence, DataReport]:
    report = DataReport(source=str(seq_dir))
    required = {}
    for stem in ("anchors", "tags", "ranges"):
        p = find_file(seq_dir, stem)
        if p is None:
            raise DataFormatError(seq_dir / f"{stem}.csv", "required file not found")
        required[stem] = p
    anchor_ids, anchors = _read_points(required["anchors"], "anchor_id", ANCHOR_COLUMNS)
    tag_ids, tags = _read_points(required["tags"], "tag_id", TAG_COLUMNS)
    t, ranges, mask = _read_ranges(required["ranges"], tag_ids, anchor_ids, on_invalid, report)
    report.check_steps(t, mask)
    meta, fix = _read_meta(seq_dir)  # the corrections to apply on load
    report.applied = dict(fix)
    kw = {}
    p = find_file(seq_dir, "imu")
    if p is not None:
        df = read_table(p, IMU_COLUMNS)
        kw["imu_t"] = df["t"].to_numpy(dtype=np.float64, copy=True)
        _check_times(p, kw["imu_t"], strict=True)
        kw["imu_t"] += float(fix.get("imu_time_offset", 0.0))
        kw["imu"] = df[IMU_COLUMNS[1:]].to_numpy(dtype=np.float64, copy=True)
        if "imu_rotation" in fix:  # IMU frame -> body frame, accelerometer and gyroscope
            R = Rotation.from_quat(fix["imu_rotation"]).as_matrix()
            kw["imu"] = np.concatenate([kw["imu"][:, :3] @ R.T, kw["imu"][:, 3:] @ R.T], axis=1)
        report.check_imu(kw["imu_t"], t)
    p = find_file(seq_dir, "groundtruth")
    if p is not None:
        df = read_table(p, GT_COLUMNS)
        kw["gt_t"] = df["t"].to_numpy(dtype=np.float64, copy=True)
        _check_times(p, kw["gt_t"], strict=True)
        gt = df[GT_COLUMNS[1:]].to_numpy(dtype=np.float64, copy=True)
        norm = np.linalg.norm(gt[:, 3:], axis=1)
        bad = np.abs(norm - 1.0) > 1e-3
        if bad.any():
            i = int(np.argmax(bad))
            raise DataFormatError(
                p, f"quaternion norm {norm[i]:.6f} is not 1 (within 1e-3)", line=i + 2, column="qw"
            )
        # Renormalise only rows that need it, so that written data reads back bit-exact.
        off_unit = np.abs(norm - 1.0) > 1e-12
        gt[off_unit, 3:] /= norm[off_unit, None]
        kw["gt_t"] += float(fix.get("gt_time_offset", 0.0))
        gt_t = kw["gt_t"]
        outside = (t < gt_t[0] - GT_COVER_TOL) | (t > gt_t[-1] + GT_COVER_TOL)
        if outside.all():
            raise DataFormatError(
                p,
                f"ground truth spans [{plain(gt_t[0])}, {plain(gt_t[-1])}] s and no range step "
                f"lies inside it (the steps span [{plain(t[0])}, {plain(t[-1])}] s): a clock "
                "offset? (meta.yaml's gt_time_offset, docs/data_format.md) Or drop this file to "
                "use the sequence for prediction only",
                column="t",
            )
        report.steps_outside_gt = int(outside.sum())
        kw["gt"] = gt
        report.gt_samples = len(gt_t)
    seq = Sequence(name, anchor_ids, anchors, tag_ids, tags, t, ranges, mask, meta=meta, **kw)
    report.check_anchors(anchors, planar=meta.planar, body_side=meta.body_side)
    report.check_alignment(seq)
    return seq, report


# ----------------------------------------------------------------------------- cache
def _cache_dir() -> Path:
    return Path(os.environ.get("NRIO_CACHE_DIR", Path.home() / ".cache" / "nrio" / "sequences"))


def _signature(seq_dir: Path, on_invalid: str = "error") -> str:
    parts = [str(seq_dir.resolve()), str(CACHE_VERSION), on_invalid]
    for p in sorted(seq_dir.iterdir()):
        if p.is_file():
            st = p.stat()
            parts.append(f"{p.name}:{st.st_size}:{st.st_mtime_ns}")
    return hashlib.sha1("|".join(parts).encode()).hexdigest()


def _cache_load(path: Path, name: str) -> tuple[Sequence, DataReport] | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        meta = Meta.from_dict(yaml.safe_load(str(d.pop("meta"))))
        report = DataReport.from_dict(yaml.safe_load(str(d.pop("report"))))
    except (OSError, ValueError, EOFError, KeyError, TypeError, yaml.YAMLError):
        return None  # absent or corrupt cache: parse the CSVs again
    kw = {k: d[k] for k in ("imu_t", "imu", "gt_t", "gt") if k in d}
    seq = Sequence(
        name,
        d["anchor_ids"].tolist(),
        d["anchors_w"],
        d["tag_ids"].tolist(),
        d["tags_b"],
        d["t"],
        d["ranges"],
        d["mask"],
        meta=meta,
        **kw,
    )
    return seq, report


def _cache_save(path: Path, seq: Sequence, report: DataReport) -> None:
    arrays = dict(
        anchor_ids=np.array(seq.anchor_ids),
        anchors_w=seq.anchors_w,
        tag_ids=np.array(seq.tag_ids),
        tags_b=seq.tags_b,
        t=seq.t,
        ranges=seq.ranges,
        mask=seq.mask,
        meta=np.array(yaml.safe_dump(seq.meta.to_dict())),
        report=np.array(yaml.safe_dump(report.to_dict())),
    )
    for k in ("imu_t", "imu", "gt_t", "gt"):
        if getattr(seq, k) is not None:
            arrays[k] = getattr(seq, k)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".npz", delete=False) as f:
            np.savez(f, **arrays)
        os.replace(f.name, path)
    except OSError as e:  # a read-only or full cache folder only costs speed
        warnings.warn(f"could not write the sequence cache {path}: {e}", stacklevel=3)


def read_sequence(
    seq_dir: str | Path, name: str | None = None, cache: bool = True, on_invalid: str = "error"
) -> Sequence:
    """Read one sequence directory of the generic format and log its `DataReport`.

    Args:
        seq_dir: the sequence directory.
        name: the sequence name (default: the directory name).
        cache: use and refresh the binary cache (``$NRIO_CACHE_DIR``, default
            ``~/.cache/nrio/sequences``).
        on_invalid: ``"error"`` (default): an invalid range value (NaN/inf, negative, zero,
            > 1 km) or a duplicated measurement is a `DataFormatError`; ``"drop"``: such rows
            are dropped and counted in the report.

    Raises:
        DataFormatError: naming the file, line and column of the first problem found.
    """
    seq, report = read_sequence_report(seq_dir, name=name, cache=cache, on_invalid=on_invalid)
    report.log()
    return seq


def read_sequence_report(
    seq_dir: str | Path, name: str | None = None, cache: bool = True, on_invalid: str = "error"
) -> tuple[Sequence, DataReport]:
    """`read_sequence` without logging: the sequence and its `DataReport`."""
    if on_invalid not in ON_INVALID:
        raise ValueError(f"on_invalid must be one of {ON_INVALID}, got {on_invalid!r}")
    seq_dir = Path(seq_dir)
    name = name or seq_dir.name
    if not seq_dir.is_dir():
        raise DataFormatError(seq_dir, "sequence directory not found")
    if cache:
        path = _cache_dir() / f"{_signature(seq_dir, on_invalid)}.npz"
        hit = _cache_load(path, name)
        if hit is not None:
            return hit
    seq, report = _parse_sequence(seq_dir, name, on_invalid)
    if cache:
        _cache_save(path, seq, report)
    return seq, report


# ----------------------------------------------------------------------------- writing
def write_sequence(seq: Sequence, seq_dir: str | Path, compress: bool = False) -> Path:
    """Write a sequence in the generic format (one range row per valid measurement).

    Args:
        compress: write gzipped CSVs (``*.csv.gz``), as the embedded datasets are stored.
    """
    seq_dir = Path(seq_dir)
    seq_dir.mkdir(parents=True, exist_ok=True)
    ext = ".csv.gz" if compress else ".csv"
    for stem in FILES:  # never leave a stale file of the other compression behind
        for e in (".csv", ".csv.gz"):
            (seq_dir / f"{stem}{e}").unlink(missing_ok=True)

    def save(df: pd.DataFrame, stem: str) -> None:
        path = seq_dir / f"{stem}{ext}"
        tmp = seq_dir / f".{stem}{ext}.tmp"
        df.to_csv(tmp, index=False, compression="gzip" if compress else None)
        os.replace(tmp, path)

    pts = lambda ids, xyz, col: pd.DataFrame(  # noqa: E731
        {col: ids, "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
    )
    save(pts(seq.anchor_ids, seq.anchors_w, "anchor_id"), "anchors")
    save(pts(seq.tag_ids, seq.tags_b, "tag_id"), "tags")
    k, i, j = np.nonzero(seq.mask)
    save(
        pd.DataFrame(
            {
                "t": seq.t[k],
                "tag_id": np.array(seq.tag_ids, dtype=object)[i],
                "anchor_id": np.array(seq.anchor_ids, dtype=object)[j],
                "range": seq.ranges[k, i, j],
            }
        ),
        "ranges",
    )
    if seq.imu is not None:
        df = pd.DataFrame(seq.imu, columns=IMU_COLUMNS[1:])
        df.insert(0, "t", seq.imu_t)
        save(df, "imu")
    if seq.gt is not None:
        df = pd.DataFrame(seq.gt, columns=GT_COLUMNS[1:])
        df.insert(0, "t", seq.gt_t)
        save(df, "groundtruth")
    (seq_dir / "meta.yaml").write_text(yaml.safe_dump(seq.meta.to_dict(), sort_keys=False))
    return seq_dir


# ----------------------------------------------------------------------------- datasets
_SLICE = re.compile(r"^(?P<name>[^\[\]]+)\[(?P<start>[0-9.]*):(?P<stop>[0-9.]*)\]$")


def read_split(
    root: str | Path,
    specs: list[str],
    cache: bool = True,
    on_invalid: str = "error",
    resample_hz: float | None = None,
    resample_max_age_s: float = 0.25,
) -> list[Sequence]:
    """Read the sequences of one split of a dataset directory.

    Each spec is a sequence directory name, optionally with a fractional slice of its steps:
    ``"fast"``, ``"fast[0:0.85]"`` (the first 85 %), ``"fast[0.85:]"`` (the rest).
    ``on_invalid`` is passed to `read_sequence`. With ``resample_hz`` the steps are assembled
    at that rate from the ranges (`nrio.data.steps.resample`, each pair's latest range at most
    ``resample_max_age_s`` old) before any slice is taken.
    """
    if resample_hz is not None:
        check_options(resample_hz, resample_max_age_s)
    root = Path(root)
    if not root.is_dir():
        raise DataFormatError(root, "dataset directory not found")
    out = []
    for spec in specs:
        spec = str(spec).strip()
        m = _SLICE.match(spec)
        name = m["name"] if m else spec
        seq, report = read_sequence_report(root / name, name, cache=cache, on_invalid=on_invalid)
        report.log(resampled=resample_hz is not None)
        if resample_hz is not None:
            n = seq.num_steps
            seq = resample(seq, resample_hz, resample_max_age_s)
            log.info(
                "%s: %d steps at %g Hz assembled from %d range steps (ranges at most %g s old); "
                "%.0f %% of the steps' pairs in range filled",
                name,
                seq.num_steps,
                resample_hz,
                n,
                resample_max_age_s,
                100 * step_fill(seq.t, seq.mask),
            )
        if m:
            start = float(m["start"]) if m["start"] else 0.0
            stop = float(m["stop"]) if m["stop"] else 1.0
            seq = seq.fraction_slice(start, stop, name=spec)
        out.append(seq)
    return out
