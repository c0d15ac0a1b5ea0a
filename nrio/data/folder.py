"""Reader and writer of the generic on-disk format (docs/data_format.md).

A sequence is a directory with anchors.csv, tags.csv, ranges.csv and optionally imu.csv,
groundtruth.csv and meta.yaml (any CSV may also be gzipped: ``ranges.csv.gz``). A dataset is a
directory of sequence directories. Every problem found is raised as a `DataFormatError` that
names the file, the line and the column. Parsed sequences are cached as ``.npz`` (keyed by the
files' sizes and modification times) so that a large sequence loads in milliseconds the second
time.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from nrio.data.errors import DataFormatError
from nrio.data.sequence import Meta, Sequence

CACHE_VERSION = 1
ANCHOR_COLUMNS = ["anchor_id", "x", "y", "z"]
TAG_COLUMNS = ["tag_id", "x", "y", "z"]
RANGE_COLUMNS = ["t", "tag_id", "anchor_id", "range"]
IMU_COLUMNS = ["t", "ax", "ay", "az", "wx", "wy", "wz"]
GT_COLUMNS = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"]
FILES = ("anchors", "tags", "ranges", "imu", "groundtruth")
MAX_PLAUSIBLE_RANGE = 1000.0  # metres: UWB two-way ranging never reaches this far


# --------------------------------------------------------------------------- reading
def find_file(seq_dir: Path, stem: str) -> Path | None:
    """The path of ``stem.csv`` or ``stem.csv.gz`` in ``seq_dir``, or None."""
    for suffix in (".csv", ".csv.gz"):
        p = seq_dir / f"{stem}{suffix}"
        if p.is_file():
            return p
    return None


def read_table(path: Path, columns: list[str], id_columns: tuple[str, ...] = ()) -> pd.DataFrame:
    """Read one CSV, checking the header, emptiness and that numeric columns are numeric."""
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
    df = df[columns]
    if len(df) == 0:
        raise DataFormatError(path, "file has a header but no rows")
    for c in columns:
        col = df[c]
        if c in id_columns:
            bad = col.isna() | (col.str.strip() == "")
            if bad.any():
                raise DataFormatError(path, "empty id", line=_line(bad), column=c)
            df[c] = col.str.strip()
            continue
        if not pd.api.types.is_numeric_dtype(col):
            num = pd.to_numeric(col, errors="coerce")
            bad = num.isna() & col.notna()
            raise DataFormatError(
                path, f"non-numeric value {col[bad].iloc[0]!r}", line=_line(bad), column=c
            )
        values = col.to_numpy(dtype=np.float64)
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.argmax(bad))
            what = "missing value" if np.isnan(values[i]) else f"non-finite value {values[i]}"
            raise DataFormatError(path, what, line=i + 2, column=c)
    return df


def _line(bad) -> int:
    """File line (header = 1) of the first True entry of a boolean Series/array."""
    return int(np.argmax(np.asarray(bad))) + 2


def _read_points(path: Path, id_col: str, columns: list[str]) -> tuple[list[str], np.ndarray]:
    df = read_table(path, columns, id_columns=(id_col,))
    ids = df[id_col].tolist()
    dup = df[id_col].duplicated()
    if dup.any():
        raise DataFormatError(path, f"duplicated id {ids[_line(dup) - 2]!r}", _line(dup), id_col)
    return ids, df[["x", "y", "z"]].to_numpy(dtype=np.float64)


def _check_times(path: Path, t: np.ndarray, strict: bool) -> None:
    d = np.diff(t)
    bad = d <= 0 if strict else d < 0
    if bad.any():
        i = int(np.argmax(bad)) + 1
        kind = "not increasing" if strict else "decreasing"
        raise DataFormatError(
            path, f"timestamps {kind}: t={t[i]!r} after t={t[i - 1]!r}", line=i + 2, column="t"
        )


def _read_ranges(path: Path, tag_ids: list[str], anchor_ids: list[str]):
    df = read_table(path, RANGE_COLUMNS, id_columns=("tag_id", "anchor_id"))
    t = df["t"].to_numpy(dtype=np.float64)
    _check_times(path, t, strict=False)
    r = df["range"].to_numpy(dtype=np.float64)
    for bad, what in (
        (r < 0, "negative range"),
        (r == 0, "zero range (omit the row when there is no measurement)"),
        (r > MAX_PLAUSIBLE_RANGE, f"implausible range (> {MAX_PLAUSIBLE_RANGE:g} m)"),
    ):
        if bad.any():
            i = int(np.argmax(bad))
            raise DataFormatError(path, f"{what}: {r[i]!r}", line=i + 2, column="range")
    tag_idx = _index_ids(path, df["tag_id"], tag_ids, "tag_id", "tags")
    anc_idx = _index_ids(path, df["anchor_id"], anchor_ids, "anchor_id", "anchors")
    steps, k = np.unique(t, return_inverse=True)
    flat = (k * len(tag_ids) + tag_idx) * len(anchor_ids) + anc_idx
    order = np.argsort(flat, kind="stable")
    dup = np.zeros(len(flat), dtype=bool)
    dup[order[1:]] = flat[order[1:]] == flat[order[:-1]]
    if dup.any():
        i = int(np.argmax(dup))
        raise DataFormatError(
            path,
            f"duplicated measurement (t={t[i]!r}, tag {df['tag_id'].iloc[i]!r}, "
            f"anchor {df['anchor_id'].iloc[i]!r})",
            line=i + 2,
        )
    shape = (len(steps), len(tag_ids), len(anchor_ids))
    ranges = np.zeros(shape)
    mask = np.zeros(shape, dtype=bool)
    ranges.reshape(-1)[flat] = r
    mask.reshape(-1)[flat] = True
    return steps, ranges, mask


def _index_ids(path: Path, col: pd.Series, ids: list[str], column: str, table: str) -> np.ndarray:
    lookup = {a: i for i, a in enumerate(ids)}
    idx = col.map(lookup)
    bad = idx.isna()
    if bad.any():
        raise DataFormatError(
            path,
            f"unknown {column} {col[bad].iloc[0]!r} (not in {table}.csv: {ids})",
            line=_line(bad),
            column=column,
        )
    return idx.to_numpy(dtype=np.int64)


def _read_meta(seq_dir: Path) -> Meta:
    path = seq_dir / "meta.yaml"
    if not path.is_file():
        return Meta()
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
    return Meta.from_dict(d)


def _parse_sequence(seq_dir: Path, name: str) -> Sequence:
    required = {}
    for stem in ("anchors", "tags", "ranges"):
        p = find_file(seq_dir, stem)
        if p is None:
            raise DataFormatError(seq_dir / f"{stem}.csv", "required file not found")
        required[stem] = p
    anchor_ids, anchors = _read_points(required["anchors"], "anchor_id", ANCHOR_COLUMNS)
    tag_ids, tags = _read_points(required["tags"], "tag_id", TAG_COLUMNS)
    t, ranges, mask = _read_ranges(required["ranges"], tag_ids, anchor_ids)
    kw = {}
    p = find_file(seq_dir, "imu")
    if p is not None:
        df = read_table(p, IMU_COLUMNS)
        kw["imu_t"] = df["t"].to_numpy(dtype=np.float64)
        _check_times(p, kw["imu_t"], strict=True)
        kw["imu"] = df[IMU_COLUMNS[1:]].to_numpy(dtype=np.float64)
    p = find_file(seq_dir, "groundtruth")
    if p is not None:
        df = read_table(p, GT_COLUMNS)
        kw["gt_t"] = df["t"].to_numpy(dtype=np.float64)
        _check_times(p, kw["gt_t"], strict=True)
        gt = df[GT_COLUMNS[1:]].to_numpy(dtype=np.float64)
        norm = np.linalg.norm(gt[:, 3:], axis=1)
        bad = np.abs(norm - 1.0) > 1e-3
        if bad.any():
            i = int(np.argmax(bad))
            raise DataFormatError(
                p, f"quaternion norm {norm[i]:.6f} is not 1 (within 1e-3)", line=i + 2, column="qw"
            )
        # Renormalise only rows that need it, so that written data reads back bit-exact.
        fix = np.abs(norm - 1.0) > 1e-12
        gt[fix, 3:] /= norm[fix, None]
        kw["gt"] = gt
    meta = _read_meta(seq_dir)
    return Sequence(name, anchor_ids, anchors, tag_ids, tags, t, ranges, mask, meta=meta, **kw)


# ----------------------------------------------------------------------------- cache
def _cache_dir() -> Path:
    return Path(os.environ.get("NRIO_CACHE_DIR", Path.home() / ".cache" / "nrio" / "sequences"))


def _signature(seq_dir: Path) -> str:
    parts = [str(seq_dir.resolve()), str(CACHE_VERSION)]
    for p in sorted(seq_dir.iterdir()):
        if p.is_file():
            st = p.stat()
            parts.append(f"{p.name}:{st.st_size}:{st.st_mtime_ns}")
    return hashlib.sha1("|".join(parts).encode()).hexdigest()


def _cache_load(path: Path, name: str) -> Sequence | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError):
        return None  # absent or corrupt cache: parse the CSVs again
    meta = Meta.from_dict(yaml.safe_load(str(d.pop("meta"))))
    kw = {k: d[k] for k in ("imu_t", "imu", "gt_t", "gt") if k in d}
    return Sequence(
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


def _cache_save(path: Path, seq: Sequence) -> None:
    arrays = dict(
        anchor_ids=np.array(seq.anchor_ids),
        anchors_w=seq.anchors_w,
        tag_ids=np.array(seq.tag_ids),
        tags_b=seq.tags_b,
        t=seq.t,
        ranges=seq.ranges,
        mask=seq.mask,
        meta=np.array(yaml.safe_dump(seq.meta.to_dict())),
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


def read_sequence(seq_dir: str | Path, name: str | None = None, cache: bool = True) -> Sequence:
    """Read one sequence directory of the generic format.

    Args:
        seq_dir: the sequence directory.
        name: the sequence name (default: the directory name).
        cache: use and refresh the binary cache (``$NRIO_CACHE_DIR``, default
            ``~/.cache/nrio/sequences``).

    Raises:
        DataFormatError: naming the file, line and column of the first problem found.
    """
    seq_dir = Path(seq_dir)
    name = name or seq_dir.name
    if not seq_dir.is_dir():
        raise DataFormatError(seq_dir, "sequence directory not found")
    if cache:
        path = _cache_dir() / f"{_signature(seq_dir)}.npz"
        seq = _cache_load(path, name)
        if seq is not None:
            return seq
    seq = _parse_sequence(seq_dir, name)
    if cache:
        _cache_save(path, seq)
    return seq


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


def read_split(root: str | Path, specs: list[str], cache: bool = True) -> list[Sequence]:
    """Read the sequences of one split of a dataset directory.

    Each spec is a sequence directory name, optionally with a fractional slice of its steps:
    ``"fast"``, ``"fast[0:0.85]"`` (the first 85 %), ``"fast[0.85:]"`` (the rest).
    """
    root = Path(root)
    if not root.is_dir():
        raise DataFormatError(root, "dataset directory not found")
    out = []
    for spec in specs:
        spec = str(spec).strip()
        m = _SLICE.match(spec)
        name = m["name"] if m else spec
        seq = read_sequence(root / name, name=name, cache=cache)
        if m:
            start = float(m["start"]) if m["start"] else 0.0
            stop = float(m["stop"]) if m["stop"] else 1.0
            seq = seq.fraction_slice(start, stop, name=spec)
        out.append(seq)
    return out
