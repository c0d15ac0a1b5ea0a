"""Per-condition metrics (inside/outside hull, missing-anchor windows) and per-frame error files."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from nrio.baselines.uls import ULS
from nrio.data.folder import write_sequence
from nrio.data.sequence import Meta
from nrio.data.synthetic import make_sequence
from nrio.evaluation.conditions import (
    align_labels,
    base_name,
    labels_dir,
    labels_for,
    read_errors_csv,
    recovery_times,
)
from nrio.evaluation.metrics import frame_errors
from nrio.evaluation.runner import evaluate_method
from nrio.sim.labels import write_table

T = 40


def _labels(seq) -> pd.DataFrame:
    k = np.arange(len(seq.t))
    return pd.DataFrame(
        {
            "t": seq.t,
            "inside_hull": k % 4 != 0,  # 10 of 40 outside
            "missing_window": (k >= 20) & (k < 30),
            "few_anchors": (k >= 24) & (k < 27),
            "num_anchors": np.where((k >= 20) & (k < 30), 2, 4),
            "num_ranges": 8,
            "num_nlos": 0,
            "num_multipath": 0,
        }
    )


@pytest.fixture
def labelled(tmp_path):
    root = tmp_path / "data"
    seq = make_sequence(T=T, name="s1", noise=0.05, seed=3)
    write_sequence(seq, root / "s1")
    write_table(_labels(seq), root / "s1", "labels")
    return root, seq


def _rmse(x):
    return float(np.sqrt(np.mean(x**2)))


def test_condition_metrics_pool_the_frames_of_each_condition(labelled, tmp_path):
    root, seq = labelled
    metrics, trajs = evaluate_method(ULS(), {"test": [seq]}, out_dir=tmp_path, data_root=root)
    err = frame_errors(trajs["test"]["s1"], seq)
    lab = _labels(seq)
    inside, missing = lab["inside_hull"].to_numpy(), lab["missing_window"].to_numpy()
    for cond, sel in (
        ("inside_hull", inside),
        ("outside_hull", ~inside),
        ("normal", ~missing),
        ("missing", missing),
    ):
        assert metrics[f"uls/test/cond/{cond}/ape_xy_rmse"] == pytest.approx(_rmse(err["xy"][sel]))
        assert metrics[f"uls/test/cond/{cond}/ape_xyz_rmse"] == pytest.approx(
            _rmse(err["xyz"][sel])
        )
        assert metrics[f"uls/test/cond/{cond}/num_frames"] == int(sel.sum())
    # the existing keys are unchanged
    assert metrics["uls/test/ape_xy_rmse"] == pytest.approx(_rmse(err["xy"]))
    assert metrics["uls/test/s1/num_frames"] == T

    df = read_errors_csv(tmp_path / "trajectories" / "uls" / "test" / "s1.errors.csv")
    assert list(df.columns[:6]) == ["t", "err_xy", "err_xyz", "err_z", "err_rot_deg", "valid"]
    np.testing.assert_allclose(df["err_xy"], err["xy"], atol=1e-6)
    np.testing.assert_allclose(df["t"], seq.t, atol=1e-6)
    np.testing.assert_array_equal(df["num_anchors"].to_numpy(int), lab["num_anchors"])
    np.testing.assert_array_equal(df["missing_window"].to_numpy(int), missing.astype(int))
    assert df["valid"].dtype == bool


def test_recovery_metrics_of_the_xyz_and_the_horizontal_error(labelled, tmp_path):
    root, seq = labelled
    metrics, trajs = evaluate_method(ULS(), {"test": [seq]}, out_dir=tmp_path, data_root=root)
    err = frame_errors(trajs["test"]["s1"], seq)
    missing = _labels(seq)["missing_window"].to_numpy()
    t = trajs["test"]["s1"].t
    for key, e in (("recovery_s_max", err["xyz"]), ("recovery_xy_s_max", err["xy"])):
        expected = recovery_times(t, e, missing, _rmse(e[~missing]))
        assert metrics[f"uls/test/cond/missing/{key}"] == pytest.approx(max(expected))
    assert metrics["uls/test/cond/missing/windows"] == len(expected)


def test_sliced_sequence_uses_the_labels_of_its_steps(labelled, tmp_path):
    root, seq = labelled
    part = seq.fraction_slice(0.5, 1.0, name="s1[0.5:]")
    assert base_name(part.name) == "s1"
    metrics, _ = evaluate_method(ULS(), {"val": [part]}, out_dir=tmp_path, data_root=root)
    # steps 20..39: 10 missing (20..29), 10 normal; outside hull at 20, 24, ..., 36
    assert metrics["uls/val/cond/missing/num_frames"] == 10
    assert metrics["uls/val/cond/normal/num_frames"] == 10
    assert metrics["uls/val/cond/outside_hull/num_frames"] == 5
    df = read_errors_csv(tmp_path / "trajectories" / "uls" / "val" / "s1_0.5.errors.csv")
    assert len(df) == 20 and df["num_anchors"].notna().all()


def test_no_labels_no_condition_keys_but_error_file(tmp_path):
    seq = make_sequence(T=20, name="plain")
    metrics, _ = evaluate_method(ULS(), {"test": [seq]}, out_dir=tmp_path)
    assert not [k for k in metrics if "/cond/" in k]
    df = read_errors_csv(tmp_path / "trajectories" / "uls" / "test" / "plain.errors.csv")
    assert len(df) == 20 and "num_anchors" not in df


def test_labels_found_in_the_simulator_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("NRIO_CACHE_DIR", str(tmp_path / "cache"))
    seq = make_sequence(T=T, name="test_000")
    seq = dataclasses.replace(seq, meta=Meta(extra={"sim": {"hash": "abc123", "scene": "x"}}))
    assert labels_for(seq) is None
    d = tmp_path / "cache" / "sim" / "abc123" / "test_000"
    d.mkdir(parents=True)
    write_table(_labels(seq), d, "labels")
    assert labels_dir(seq) == d
    lab = labels_for(seq)
    assert lab is not None and lab["inside_hull"].dtype == bool


def test_align_labels_by_time_and_unmatched_frames():
    lab = pd.DataFrame({"t": [0.0, 0.1, 0.2], "inside_hull": [True, False, True]})
    rows, found = align_labels(lab, np.array([-0.1, 0.1, 0.2 + 1e-9, 0.15, 0.35, 0.5]))
    # exact stamps; between stored steps (resampled steps) the latest label at most 0.25 s old
    np.testing.assert_array_equal(found, [False, True, True, True, True, False])
    np.testing.assert_array_equal(rows["inside_hull"].to_numpy()[1:5], [False, True, False, True])


def test_broken_labels_warn_and_are_ignored(tmp_path):
    root = tmp_path / "data"
    seq = make_sequence(T=10, name="s1")
    write_sequence(seq, root / "s1")
    (root / "s1" / "labels.csv").write_text("t,inside_hull\n0,1\n")
    with pytest.warns(UserWarning, match="condition labels"):
        assert labels_for(seq, root) is None


def test_recovery_times_after_each_missing_anchor_window():
    """Seconds after a window ends until the trailing 1 s mean error is back within 1.5 x the
    normal RMSE; 0 if it never left; with ``or_before`` the bar is at least the error the
    window was entered with."""
    t = np.arange(0, 30, 0.1)
    missing = ((t >= 5) & (t < 10)) | ((t >= 20) & (t < 25))
    err = np.full_like(t, 0.1)
    err[(t >= 10) & (t < 13)] = 1.0  # the first window's error lasts 3 s after it
    err[(t >= 17) & (t < 27)] = 0.5  # the second is entered (and left) with 0.5 m
    rec = recovery_times(t, err, missing, reference=0.1)
    assert rec[0] == pytest.approx(3.9, abs=0.11)  # 3 s + the 1 s trailing mean
    assert rec[1] == pytest.approx(2.9, abs=0.11)
    before = recovery_times(t, err, missing, reference=0.1, or_before=True)
    assert before[0] == pytest.approx(rec[0])  # entered at the normal error
    assert before[1] == 0.0  # never above the 0.5 m it was entered with
    flat = recovery_times(t, np.full_like(t, 0.1), missing, reference=0.1)
    assert flat == [0.0, 0.0]
    assert recovery_times(t, err, np.zeros_like(missing), 0.1) == []
