"""Bad data in the generic format and the importer: each is a clear error naming file, line and
column, or a documented graceful path counted in the data report logged at load."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from nrio.data.errors import DataFormatError
from nrio.data.folder import read_sequence, read_sequence_report, read_split, write_sequence
from nrio.data.importers import planar_cuhksz as pc
from nrio.data.sequence import Sequence
from nrio.data.synthetic import make_sequence
from nrio.lsq.uls import solve_sequence


@pytest.fixture
def seq_dir(tmp_path) -> Path:
    return write_sequence(make_sequence(T=10, with_imu=True), tmp_path / "s")


def _lines(p: Path) -> list[str]:
    return p.read_text().splitlines()


def _write(p: Path, lines: list[str]) -> None:
    p.write_text("\n".join(lines) + "\n")


def _set_range(p: Path, line: int, value: str) -> None:
    lines = _lines(p)
    t, tag, anc, _ = lines[line - 1].split(",")
    lines[line - 1] = f"{t},{tag},{anc},{value}"
    _write(p, lines)


def _error(seq_dir, **kw) -> DataFormatError:
    with pytest.raises(DataFormatError) as e:
        read_sequence(seq_dir, cache=False, **kw)
    return e.value


# ---------------------------------------------------------------- columns and types
def test_row_with_an_extra_field(seq_dir):
    p = seq_dir / "ranges.csv"
    lines = _lines(p)
    lines[5] += ",7.0"
    _write(p, lines)
    e = _error(seq_dir)
    assert e.path == str(p) and "cannot parse" in str(e) and "line 6" in str(e)


def test_row_with_a_missing_field(seq_dir):
    p = seq_dir / "anchors.csv"
    lines = _lines(p)
    lines[2] = ",".join(lines[2].split(",")[:3])
    _write(p, lines)
    e = _error(seq_dir)
    assert (e.path, e.line, e.column) == (str(p), 3, "z") and "missing value" in str(e)


def test_extra_column_is_ignored_with_a_warning(seq_dir):
    p = seq_dir / "imu.csv"
    df = pd.read_csv(p)
    df["temperature"] = 21.0
    df.to_csv(p, index=False)
    with pytest.warns(UserWarning, match="ignoring extra column.*temperature"):
        seq = read_sequence(seq_dir, cache=False)
    assert seq.imu.shape[1] == 6


@pytest.mark.parametrize(
    "stem,column", [("anchors", "x"), ("tags", "z"), ("imu", "wz"), ("groundtruth", "qx")]
)
def test_wrong_type_names_file_line_column(seq_dir, stem, column):
    p = seq_dir / f"{stem}.csv"
    df = pd.read_csv(p, dtype=str)
    df.loc[1, column] = "1.0m"
    df.to_csv(p, index=False)
    e = _error(seq_dir)
    assert (e.path, e.line, e.column) == (str(p), 3, column) and "1.0m" in str(e)


def test_blank_line_inside_a_file(seq_dir):
    p = seq_dir / "ranges.csv"
    lines = _lines(p)
    lines.insert(4, "")
    _write(p, lines)
    e = _error(seq_dir)
    assert e.line == 5 and "missing value" in str(e)


def test_empty_id(seq_dir):
    p = seq_dir / "ranges.csv"
    lines = _lines(p)
    t, _, anc, r = lines[3].split(",")
    lines[3] = f"{t}, ,{anc},{r}"
    _write(p, lines)
    e = _error(seq_dir)
    assert (e.line, e.column) == (4, "tag_id") and "empty id" in str(e)


def test_ids_with_spaces_are_stripped(seq_dir):
    p = seq_dir / "ranges.csv"
    lines = _lines(p)
    t, tag, anc, r = lines[3].split(",")
    lines[3] = f"{t}, {tag} ,{anc} ,{r}"
    _write(p, lines)
    assert read_sequence(seq_dir, cache=False).mask.all()


# ----------------------------------------------------------- invalid ranges: drop mode
BAD = {
    "nan": "missing range value",
    "": "missing range value",
    "inf": "non-finite range",
    "-inf": "non-finite range",
    "-0.5": "negative range",
    "0": "zero range",
    "1e6": "implausible range",
}


@pytest.mark.parametrize("value,reason", list(BAD.items()))
def test_invalid_range_is_an_error_by_default(seq_dir, value, reason):
    _set_range(seq_dir / "ranges.csv", 7, value)
    e = _error(seq_dir)
    assert (e.line, e.column) == (7, "range") and reason.split()[0] in str(e)


def test_drop_mode_drops_counts_and_logs(seq_dir, caplog):
    p = seq_dir / "ranges.csv"
    before = read_sequence(seq_dir, cache=False)
    for line, value in zip(range(3, 3 + len(BAD)), BAD, strict=True):
        _set_range(p, line, value)
    lines = _lines(p)
    lines.insert(20, lines[19])  # a duplicated measurement (line 21 repeats line 20)
    _write(p, lines)
    with caplog.at_level(logging.INFO, logger="nrio.data"):
        seq = read_sequence(seq_dir, cache=False, on_invalid="drop")
    _, report = read_sequence_report(seq_dir, cache=False, on_invalid="drop")
    assert report.num_dropped == len(BAD) + 1 and report.range_rows == len(lines) - 1
    assert report.dropped["missing range value (NaN or empty)"] == 2
    assert report.first_line["negative range"] == 7
    assert report.dropped["duplicated measurement (kept the first)"] == 1
    assert report.measurements == seq.mask.sum() == before.mask.sum() - len(BAD)
    assert np.isfinite(seq.ranges).all() and (seq.ranges[seq.mask] > 0).all()
    # the report is logged: one summary and one warning per reason
    assert "dropped 8 of" in caplog.text and "negative range (first at line 7)" in caplog.text
    warned = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == len(set(BAD.values())) + 1


def test_drop_mode_step_with_only_bad_rows_disappears(tmp_path):
    seq = make_sequence(T=5)
    d = write_sequence(seq, tmp_path / "s")
    df = pd.read_csv(d / "ranges.csv")
    df.loc[df.t == df.t.iloc[0], "range"] = -1.0  # every range of the first step
    df.to_csv(d / "ranges.csv", index=False)
    back = read_sequence(d, cache=False, on_invalid="drop")
    np.testing.assert_array_equal(back.t, seq.t[1:])


def test_drop_mode_with_nothing_left_is_an_error(seq_dir):
    p = seq_dir / "ranges.csv"
    df = pd.read_csv(p)
    df["range"] = 0.0
    df.to_csv(p, index=False)
    e = _error(seq_dir, on_invalid="drop")
    assert "no valid range left" in str(e) and e.path == str(p)


def test_drop_mode_keeps_unknown_ids_an_error(seq_dir):
    p = seq_dir / "ranges.csv"
    lines = _lines(p)
    t, tag, _, r = lines[3].split(",")
    lines[3] = f"{t},{tag},ghost,{r}"
    _write(p, lines)
    e = _error(seq_dir, on_invalid="drop")
    assert (e.line, e.column) == (4, "anchor_id") and "ghost" in str(e)


def test_bad_on_invalid_value():
    with pytest.raises(ValueError, match="on_invalid"):
        read_sequence("anywhere", on_invalid="ignore")


def test_drop_mode_is_cached_separately_with_its_report(seq_dir):
    _set_range(seq_dir / "ranges.csv", 5, "-3")
    with pytest.raises(DataFormatError):
        read_sequence(seq_dir)
    a, ra = read_sequence_report(seq_dir, on_invalid="drop")
    b, rb = read_sequence_report(seq_dir, on_invalid="drop")  # from the cache
    assert ra == rb and rb.dropped == {"negative range": 1}
    np.testing.assert_array_equal(a.mask, b.mask)
    with pytest.raises(DataFormatError):  # the error mode is not fooled by the drop cache
        read_sequence(seq_dir)


def test_read_split_passes_on_invalid(tmp_path):
    d = write_sequence(make_sequence(T=10), tmp_path / "root" / "s")
    _set_range(d / "ranges.csv", 2, "nan")
    (seq,) = read_split(tmp_path / "root", ["s[0:0.5]"], on_invalid="drop")
    assert len(seq) == 5


# ------------------------------------------------------------------- times, IMU, GT
def test_duplicated_range_timestamps_form_one_step(tmp_path):
    seq = make_sequence(T=4)
    d = write_sequence(seq, tmp_path / "s")
    back = read_sequence(d, cache=False)
    assert back.num_steps == 4  # all rows of one t are one step (rows share timestamps)


def test_imu_gap_and_rate_change_are_reported_not_altered(tmp_path, caplog):
    seq = make_sequence(T=100, with_imu=True)
    t = np.concatenate([np.arange(0, 4, 0.005), np.arange(4.5, 10, 0.01)])  # 200 Hz, gap, 100 Hz
    seq = dataclasses.replace(seq, imu_t=t, imu=np.zeros((len(t), 6)) + [0, 0, 9.81, 0, 0, 0])
    d = write_sequence(seq, tmp_path / "s")
    with caplog.at_level(logging.WARNING, logger="nrio.data"):
        back = read_sequence(d, cache=False)
    _, report = read_sequence_report(d, cache=False)
    np.testing.assert_array_equal(back.imu_t, t)
    assert report.imu_gaps == 1 and report.imu_max_gap_s == pytest.approx(0.505)
    assert report.imu_rates_hz == [100.0, 200.0]
    assert "IMU has 1 gap" in caplog.text and "IMU rate changes" in caplog.text


def test_imu_not_covering_the_steps_is_reported(tmp_path):
    seq = make_sequence(T=50, with_imu=True)
    keep = seq.imu_t < 2.0
    seq = dataclasses.replace(seq, imu_t=seq.imu_t[keep], imu=seq.imu[keep])
    _, report = read_sequence_report(write_sequence(seq, tmp_path / "s"), cache=False)
    assert any("does not cover" in w for w in report.warnings)


def test_no_ground_truth_is_fine_for_prediction_an_error_for_training(tmp_path):
    from datamodules import WindowDataModule
    from nrio.baselines.uls import ULS
    from nrio.evaluation.runner import evaluate_method

    root = tmp_path / "root"
    for name in ("a", "b"):
        d = write_sequence(make_sequence(T=40, planar=True, name=name), root / name)
    (d / "groundtruth.csv").unlink()
    seq, report = read_sequence_report(d, cache=False)
    assert not seq.has_gt and "no ground truth" in report.summary()
    _, trajs = evaluate_method(ULS(), {"test": [seq]}, out_dir=tmp_path / "out")
    assert np.isfinite(trajs["test"]["b"].poses).all()
    assert list((tmp_path / "out").rglob("b.tum"))
    dm = WindowDataModule(
        data={"root": str(root), "train": ["b"], "val": [], "test": []}, window=4, stride=4
    )
    with pytest.raises(ValueError, match="without ground truth.*'b'"):
        dm.setup()


def test_ground_truth_not_covering_every_step(seq_dir):
    p = seq_dir / "groundtruth.csv"
    _write(p, _lines(p)[:-3])  # the last steps have no ground truth around them
    seq, report = read_sequence_report(seq_dir, cache=False)
    assert report.steps_outside_gt == 3
    assert "3 range step(s) outside the ground truth's span" in report.summary()
    assert seq.gt_covered().sum() == seq.num_steps - 3
    inner = seq.within_gt()
    assert inner.num_steps == seq.num_steps - 3 and inner.name == seq.name


def test_ground_truth_without_overlap_is_an_error_in_plain_numbers(seq_dir):
    p = seq_dir / "groundtruth.csv"
    lines = _lines(p)
    shifted = [lines[0]] + [
        ",".join([f"{float(r.split(',')[0]) + 1734501485.5:.6f}", *r.split(",")[1:]])
        for r in lines[1:]
    ]
    _write(p, shifted)
    e = _error(seq_dir)
    assert e.path == str(p) and "no range step lies inside it" in str(e)
    assert "gt_time_offset" in str(e) and "np.float64" not in str(e)
    assert "[1734501485.500, " in str(e)


def test_empty_directory_and_empty_sequence(tmp_path):
    (tmp_path / "e").mkdir()
    e = _error(tmp_path / "e")
    assert e.path.endswith("anchors.csv") and "not found" in str(e)
    d = write_sequence(make_sequence(T=3), tmp_path / "s")
    (d / "ranges.csv").write_text("t,tag_id,anchor_id,range\n")
    assert "no rows" in str(_error(d))


def test_degenerate_anchor_layouts_are_reported(tmp_path):
    line = np.array([[x, 0.0, 1.0] for x in (-3.0, -1.0, 1.0, 3.0)])
    _, r = read_sequence_report(
        write_sequence(make_sequence(T=3, anchors=line), tmp_path / "a"), cache=False
    )
    assert any("colinear" in w for w in r.warnings)
    flat = np.array([[-3, -3, 1.0], [3, -3, 1.0], [3, 3, 1.0], [-3, 3, 1.0]])
    _, r = read_sequence_report(
        write_sequence(make_sequence(T=3, anchors=flat), tmp_path / "b"), cache=False
    )
    assert any("coplanar" in w and "mirror image" in w for w in r.warnings)
    seq = make_sequence(T=3, anchors=flat)
    seq.meta.body_side = "below"
    _, r = read_sequence_report(write_sequence(seq, tmp_path / "d"), cache=False)
    assert not r.warnings  # the installation's prior resolves the mirror images
    _, r = read_sequence_report(
        write_sequence(make_sequence(T=3, anchors=flat, planar=True), tmp_path / "c"), cache=False
    )
    assert not r.warnings  # coplanar anchors are fine for planar sequences


@pytest.mark.parametrize("value", ["sideways", 1, True])
def test_bad_body_side_in_meta_names_file_and_key(tmp_path, value):
    d = write_sequence(make_sequence(T=3), tmp_path / "s")
    (d / "meta.yaml").write_text(f"planar: false\nbody_side: {value}\n")
    e = _error(d)
    assert e.path.endswith("meta.yaml") and "'body_side'" in str(e)


def test_body_side_reaches_uls_through_the_sequence(tmp_path):
    """meta.yaml's body_side is ULS's side prior for the sequence (and round-trips)."""
    flat = np.array([[-3, -3, 1.0], [3, -3, 1.0], [3, 3, 1.0], [-3, 3, 1.0]])
    seq = make_sequence(T=6, anchors=flat, height=-1.0)
    seq.meta.body_side = "below"
    back = read_sequence(write_sequence(seq, tmp_path / "s"), cache=False)
    assert back.meta.body_side == "below" and back.meta.side == -1.0
    assert solve_sequence(back).valid.all()
    back.meta.body_side = None
    assert not solve_sequence(back).valid.any()  # mirror_ambiguous without the prior
    assert solve_sequence(back, side=-1).valid.all()  # the option is the same prior


# ------------------------------------------------------------- in-memory sequences
@pytest.mark.parametrize(
    "change,word",
    [
        (lambda s: {"anchors_w": s.anchors_w * np.nan}, "anchors_w has a non-finite"),
        (lambda s: {"t": s.t[::-1].copy()}, "t is not strictly increasing"),
        (lambda s: {"ranges": np.where(s.mask, np.nan, 0)}, "must be finite and > 0"),
        (lambda s: {"ranges": -s.ranges}, "must be finite and > 0"),
        (lambda s: {"gt": s.gt + np.inf}, "gt has a non-finite"),
    ],
)
def test_sequence_refuses_bad_arrays(change, word):
    s = make_sequence(T=5)
    with pytest.raises(ValueError, match=word) as e:
        dataclasses.replace(s, **change(s))
    assert "synthetic" in str(e.value)


def test_nan_behind_the_mask_is_fine():
    s = make_sequence(T=5)
    mask = s.mask.copy()
    mask[2] = False
    ranges = s.ranges.copy()
    ranges[2] = np.nan
    out = dataclasses.replace(s, ranges=ranges, mask=mask)
    assert np.isfinite(out.ranges).all() and (out.ranges[2] == 0).all()
    assert isinstance(out, Sequence)


# ---------------------------------------------------------------------- importer
def _original(src: Path, n: int = 20, bad: dict | None = None) -> None:
    aligned = src / "aligned"
    aligned.mkdir(parents=True, exist_ok=True)
    day = 738748.4 + np.arange(n) * 0.01 / 86400
    cols = [f"t{i}_a{j}" for i in range(3) for j in range(8)]
    uwb = pd.DataFrame(np.full((n, 24), 3.0) + np.arange(24) * 0.01, columns=cols)
    for (row, col), v in (bad or {}).items():
        uwb.loc[row, cols[col]] = v
    uwb.insert(0, "datenum", day)
    uwb.to_csv(aligned / "UWB_dynamic_exp_mid.csv", index=False)
    pd.DataFrame({"datenum": day, "x": 0.1, "y": 0.5, "yaw_deg": 90.0}).to_csv(
        aligned / "motion_capture_dynamic_exp_mid.csv", index=False
    )


def test_importer_drops_and_counts_bad_cells(tmp_path, caplog):
    bad = {(1, 0): 0.0, (2, 1): np.nan, (3, 2): -1.0, (4, 3): 5000.0, (5, 4): np.inf}
    _original(tmp_path, bad=bad)
    seq, report = pc.load_track_report(tmp_path, "mid")
    assert seq.mask.sum() == 20 * 24 - len(bad) and report.num_dropped == len(bad)
    assert report.first_line["negative range"] == 5  # row 3 is file line 5
    assert report.first_line["zero range (no measurement)"] == 3
    with caplog.at_level(logging.WARNING, logger="nrio.data"):
        pc.load_track(tmp_path, "mid")
    assert "implausible" in caplog.text and "UWB_dynamic_exp_mid.csv" in caplog.text
    # what it writes reads back without error
    d = write_sequence(seq, tmp_path / "out")
    assert read_sequence(d, cache=False).mask.sum() == seq.mask.sum()


def test_importer_non_numeric_cell_names_line_and_column(tmp_path):
    _original(tmp_path)
    p = tmp_path / "aligned" / "UWB_dynamic_exp_mid.csv"
    lines = _lines(p)
    f = lines[6].split(",")
    f[3] = "n/a?"
    lines[6] = ",".join(f)
    _write(p, lines)
    with pytest.raises(DataFormatError) as e:
        pc.load_track(tmp_path, "mid")
    assert (e.value.line, e.value.column) == (7, "t0_a2")


def test_importer_duplicated_timestamps(tmp_path):
    _original(tmp_path)
    for name in ("UWB_dynamic_exp_mid.csv", "motion_capture_dynamic_exp_mid.csv"):
        p = tmp_path / "aligned" / name
        lines = _lines(p)
        lines[4] = lines[3]
        _write(p, lines)
    with pytest.raises(DataFormatError) as e:
        pc.load_track(tmp_path, "mid")
    assert e.value.path.endswith("UWB_dynamic_exp_mid.csv") and e.value.line == 5
