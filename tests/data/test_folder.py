"""Reader/writer of the generic format: round trips, caching and every bad input."""

from __future__ import annotations

import dataclasses
import gzip
from pathlib import Path

import numpy as np
import pytest

from nrio.data.errors import DataFormatError
from nrio.data.folder import read_sequence, read_split, write_sequence
from nrio.data.synthetic import make_sequence


def _same(a, b):
    assert a.anchor_ids == b.anchor_ids and a.tag_ids == b.tag_ids
    for k in ("anchors_w", "tags_b", "t", "ranges", "mask", "imu_t", "imu", "gt_t", "gt"):
        x, y = getattr(a, k), getattr(b, k)
        assert (x is None) == (y is None), k
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=k)
    assert a.meta == b.meta


@pytest.mark.parametrize("compress", [False, True])
def test_round_trip_exact(tmp_path, compress):
    seq = make_sequence(T=30, with_imu=True)
    mask = seq.mask.copy()
    mask[3, 1, 2] = False  # a missing measurement
    mask[5] = False  # a step without any range has no row, so it is not a step once read back
    seq = dataclasses.replace(seq, mask=mask)
    write_sequence(seq, tmp_path / "s", compress=compress)
    back = read_sequence(tmp_path / "s", name=seq.name, cache=False)
    keep = mask.any(axis=(1, 2))
    expected = dataclasses.replace(seq, t=seq.t[keep], ranges=seq.ranges[keep], mask=mask[keep])
    _same(expected, back)


def test_planar_meta_round_trip(tmp_path):
    seq = make_sequence(T=5, planar=True, height=0.964)
    seq.meta.extra["source"] = "unit test"
    write_sequence(seq, tmp_path / "s")
    back = read_sequence(tmp_path / "s", cache=False)
    assert (
        back.meta.planar and back.meta.height == 0.964 and back.meta.extra["source"] == "unit test"
    )


def test_cache_hit_and_invalidation(tmp_path):
    seq = make_sequence(T=10)
    d = write_sequence(seq, tmp_path / "s")
    a = read_sequence(d)
    cached = list((tmp_path / "cache").glob("*.npz"))
    assert len(cached) == 1
    b = read_sequence(d)
    _same(a, b)
    # Editing a file changes its size/mtime, so the cache is not used.
    text = (d / "ranges.csv").read_text().splitlines()
    (d / "ranges.csv").write_text("\n".join(text[:-3]) + "\n")
    c = read_sequence(d)
    assert c.mask.sum() == a.mask.sum() - 3


def test_corrupt_cache_is_ignored(tmp_path):
    d = write_sequence(make_sequence(T=10), tmp_path / "s")
    read_sequence(d)
    for f in (tmp_path / "cache").glob("*.npz"):
        f.write_bytes(b"garbage")
    assert read_sequence(d).num_steps == 10


def test_fraction_slices(tmp_path):
    write_sequence(make_sequence(T=100), tmp_path / "root" / "s")
    head, tail = read_split(tmp_path / "root", ["s[0:0.8]", "s[0.8:]"])
    assert (len(head), len(tail)) == (80, 20)
    assert head.t[-1] < tail.t[0]
    assert head.gt_t[0] <= head.t[0] and head.gt_t[-1] >= head.t[-1]
    assert head.imu is None


# ------------------------------------------------------------------------- bad inputs
@pytest.fixture
def seq_dir(tmp_path) -> Path:
    return write_sequence(make_sequence(T=10, with_imu=True), tmp_path / "s")


def _edit(path: Path, line: int, new: str) -> None:
    lines = path.read_text().splitlines()
    lines[line - 1] = new
    path.write_text("\n".join(lines) + "\n")


def _error(seq_dir) -> DataFormatError:
    with pytest.raises(DataFormatError) as e:
        read_sequence(seq_dir, cache=False)
    return e.value


def test_missing_column(seq_dir):
    p = seq_dir / "ranges.csv"
    _edit(p, 1, "t,tag_id,anchor,range")
    e = _error(seq_dir)
    assert e.path == str(p) and "anchor_id" in str(e) and "missing column" in str(e)


def test_non_numeric_value(seq_dir):
    p = seq_dir / "ranges.csv"
    lines = p.read_text().splitlines()
    t, tag, anc, _ = lines[4].split(",")
    _edit(p, 5, f"{t},{tag},{anc},abc")
    e = _error(seq_dir)
    assert (e.line, e.column) == (5, "range") and "abc" in str(e)


@pytest.mark.parametrize(
    "bad,word",
    [
        ("-1.5", "negative"),
        ("nan", "missing"),
        ("inf", "non-finite"),
        ("0", "zero"),
        ("5000", "implausible"),
    ],
)
def test_bad_range_values(seq_dir, bad, word):
    p = seq_dir / "ranges.csv"
    t, tag, anc, _ = p.read_text().splitlines()[6].split(",")
    _edit(p, 7, f"{t},{tag},{anc},{bad}")
    e = _error(seq_dir)
    assert (e.line, e.column) == (7, "range") and word in str(e)


@pytest.mark.parametrize("column", ["tag_id", "anchor_id"])
def test_unknown_id(seq_dir, column):
    p = seq_dir / "ranges.csv"
    t, tag, anc, r = p.read_text().splitlines()[3].split(",")
    row = f"{t},ghost,{anc},{r}" if column == "tag_id" else f"{t},{tag},ghost,{r}"
    _edit(p, 4, row)
    e = _error(seq_dir)
    assert (e.line, e.column) == (4, column) and "ghost" in str(e)


def test_non_monotonic_range_times(seq_dir):
    p = seq_dir / "ranges.csv"
    lines = p.read_text().splitlines()
    _, tag, anc, r = lines[-1].split(",")
    lines.append(f"0.0,{tag},{anc},{r}")  # goes back in time
    p.write_text("\n".join(lines) + "\n")
    e = _error(seq_dir)
    assert e.line == len(lines) and e.column == "t" and "decreasing" in str(e)


@pytest.mark.parametrize("stem", ["imu", "groundtruth"])
def test_non_increasing_sensor_times(seq_dir, stem):
    p = seq_dir / f"{stem}.csv"
    lines = p.read_text().splitlines()
    lines[3] = lines[2]  # duplicated timestamp
    p.write_text("\n".join(lines) + "\n")
    e = _error(seq_dir)
    assert e.path == str(p) and e.line == 4 and "not increasing" in str(e)


def test_duplicated_measurement(seq_dir):
    p = seq_dir / "ranges.csv"
    lines = p.read_text().splitlines()
    lines.insert(3, lines[2])
    p.write_text("\n".join(lines) + "\n")
    e = _error(seq_dir)
    assert "duplicated measurement" in str(e) and e.line == 4


@pytest.mark.parametrize("stem", ["anchors", "tags", "ranges", "imu", "groundtruth"])
def test_empty_file(seq_dir, stem):
    (seq_dir / f"{stem}.csv").write_text("")
    e = _error(seq_dir)
    assert e.path.endswith(f"{stem}.csv") and "empty" in str(e)


def test_header_only_file(seq_dir):
    (seq_dir / "ranges.csv").write_text("t,tag_id,anchor_id,range\n")
    assert "no rows" in str(_error(seq_dir))


def test_missing_required_file(seq_dir):
    (seq_dir / "tags.csv").unlink()
    e = _error(seq_dir)
    assert e.path.endswith("tags.csv") and "not found" in str(e)


def test_duplicated_anchor_id(seq_dir):
    p = seq_dir / "anchors.csv"
    lines = p.read_text().splitlines()
    lines[2] = lines[1]
    p.write_text("\n".join(lines) + "\n")
    e = _error(seq_dir)
    assert e.line == 3 and e.column == "anchor_id"


def test_bad_quaternion(seq_dir):
    p = seq_dir / "groundtruth.csv"
    fields = p.read_text().splitlines()[2].split(",")
    fields[-1] = "7.0"
    _edit(p, 3, ",".join(fields))
    e = _error(seq_dir)
    assert e.line == 3 and "quaternion" in str(e)


def test_bad_meta(seq_dir):
    (seq_dir / "meta.yaml").write_text("planar: true\n")
    assert "height" in str(_error(seq_dir))
    (seq_dir / "meta.yaml").write_text("planar: [1, 2\n")
    assert "invalid YAML" in str(_error(seq_dir))


def test_gzipped_file_errors_name_the_gz(tmp_path):
    d = write_sequence(make_sequence(T=5), tmp_path / "s", compress=True)
    with gzip.open(d / "ranges.csv.gz", "wt") as f:
        f.write("t,tag_id,anchor_id,range\n0.0,t0,a0,-1\n")
    e = _error(d)
    assert e.path.endswith("ranges.csv.gz") and e.line == 2


def test_missing_dataset_and_sequence(tmp_path):
    with pytest.raises(DataFormatError, match="dataset directory not found"):
        read_split(tmp_path / "nope", ["a"])
    (tmp_path / "root").mkdir()
    with pytest.raises(DataFormatError, match="sequence directory not found"):
        read_split(tmp_path / "root", ["a"])
