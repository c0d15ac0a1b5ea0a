"""APE metrics, TUM files and the evaluation runner."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nrio.baselines.uls import ULS
from nrio.data.synthetic import make_sequence
from nrio.data.trajectory import Trajectory, hold_last_valid
from nrio.evaluation.metrics import frame_errors, summarize
from nrio.evaluation.runner import evaluate_method, write_json
from nrio.evaluation.tum import read_tum, write_tum
from nrio.geometry.poses import interpolate_poses


def test_zero_error_on_ground_truth():
    seq = make_sequence(T=20)
    err = frame_errors(Trajectory(seq.t, seq.gt, np.ones(20, bool)), seq)
    for v in err.values():
        assert np.abs(v).max() < 1e-6


def test_known_offsets_give_known_rmse():
    seq = make_sequence(T=4)
    est = seq.gt.copy()
    est[:, 0] += [0.1, -0.1, 0.3, 0.0]
    est[:, 2] += [0.0, 0.0, 0.4, 0.0]
    s = summarize(frame_errors(Trajectory(seq.t, est, np.ones(4, bool)), seq), np.ones(4, bool))
    assert s["ape_xy_rmse"] == pytest.approx(np.sqrt((0.01 + 0.01 + 0.09) / 4))
    assert s["ape_xyz_rmse"] == pytest.approx(np.sqrt((0.01 + 0.01 + 0.25) / 4))
    assert s["ape_xy_max"] == pytest.approx(0.3)


def test_rotation_error_degrees():
    seq = make_sequence(T=3)
    est = seq.gt.copy()
    est[:, 3:] = (
        Rotation.from_quat(seq.gt[:, 3:]) * Rotation.from_euler("z", 10, degrees=True)
    ).as_quat()
    err = frame_errors(Trajectory(seq.t, est, np.ones(3, bool)), seq)
    np.testing.assert_allclose(err["rot_deg"], 10.0, atol=1e-6)


def test_ground_truth_is_interpolated_at_estimate_times():
    t = np.array([0.0, 1.0])
    poses = np.array(
        [[0, 0, 0, 0, 0, 0, 1], [2, 0, 0, 0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]], float
    )
    mid = interpolate_poses(t, poses, np.array([0.5]))[0]
    np.testing.assert_allclose(mid[:3], [1, 0, 0])
    np.testing.assert_allclose(Rotation.from_quat(mid[3:]).as_euler("zyx", degrees=True)[0], 45)
    with pytest.raises(ValueError, match="outside"):
        interpolate_poses(t, poses, np.array([1.5]))


def test_trajectory_refuses_nan():
    with pytest.raises(ValueError, match="non-finite"):
        Trajectory(np.zeros(1), np.full((1, 7), np.nan), np.ones(1, bool))


def test_hold_last_valid():
    poses = np.arange(5)[:, None] * np.ones((1, 7))
    out = hold_last_valid(poses, np.array([False, True, False, False, True]))
    np.testing.assert_array_equal(out[:, 0], [1, 1, 1, 1, 4])


def test_tum_round_trip(tmp_path):
    seq = make_sequence(T=10)
    p = write_tum(tmp_path / "a" / "x.tum", seq.t, seq.gt)
    t, poses = read_tum(p)
    np.testing.assert_allclose(t, seq.t, atol=1e-6)
    np.testing.assert_allclose(poses, seq.gt, atol=1e-6)
    assert len(p.read_text().splitlines()[0].split()) == 8
    with pytest.raises(ValueError, match="non-finite"):
        write_tum(tmp_path / "bad.tum", seq.t, np.full_like(seq.gt, np.nan))


def test_runner_keys_and_files(tmp_path):
    seqs = {
        "test": [make_sequence(T=30, name="s1", noise=0.01), make_sequence(T=20, name="s2", seed=2)]
    }
    metrics, trajs = evaluate_method(ULS(), seqs, out_dir=tmp_path)
    for key in (
        "uls/test/ape_xy_rmse",
        "uls/test/ape_xyz_rmse",
        "uls/test/frames_per_s",
        "uls/test/s1/ape_xy_rmse",
        "uls/test/s2/num_frames",
    ):
        assert key in metrics, key
    assert metrics["uls/test/num_frames"] == 50
    pooled = np.concatenate(
        [
            frame_errors(trajs["test"][n], s)["xy"]
            for n, s in zip(("s1", "s2"), seqs["test"], strict=True)
        ]
    )
    assert metrics["uls/test/ape_xy_rmse"] == pytest.approx(np.sqrt((pooled**2).mean()))
    assert (tmp_path / "trajectories" / "uls" / "test" / "s1.tum").is_file()
    assert (tmp_path / "trajectories" / "uls" / "test" / "s1.gt.tum").is_file()
    write_json(tmp_path / "m.json", metrics)
    assert json.loads((tmp_path / "m.json").read_text()) == metrics
    with pytest.raises(ValueError):
        write_json(tmp_path / "nan.json", {"x": float("nan")})


class _Fixed:
    """A method that returns given poses and validity."""

    needs_training = False

    def __init__(self, name, poses, valid, rot_valid=None):
        self.name, self.poses, self.valid, self.rot_valid = name, poses, valid, rot_valid

    def estimate(self, seq):
        n = len(seq)
        rot = None if self.rot_valid is None else self.rot_valid[:n]
        return Trajectory(seq.t, self.poses[:n], self.valid[:n], rot_valid=rot)


def test_frames_outside_ground_truth_are_counted_not_scored(tmp_path):
    import dataclasses

    seq = make_sequence(T=30)
    est = seq.gt.copy()
    est[:5, 0] += 100.0  # wrong where no ground truth will be: must not count
    est[5:, 0] += 0.1
    partial = dataclasses.replace(seq, gt_t=seq.gt_t[5:], gt=seq.gt[5:])
    m, _ = evaluate_method(
        _Fixed("fx", est, np.ones(30, bool)), {"test": [partial]}, out_dir=tmp_path, warmup=False
    )
    assert m["fx/test/ape_xy_rmse"] == pytest.approx(0.1)
    assert m["fx/test/num_frames"] == 25
    assert m["fx/test/frames_outside_gt"] == 5
    assert m[f"fx/test/{seq.name}/frames_outside_gt"] == 5
    base = tmp_path / "trajectories" / "fx" / "test"
    assert len(read_tum(base / f"{seq.name}.tum")[0]) == 30  # every estimate is written
    assert len(read_tum(base / f"{seq.name}.gt.tum")[0]) == 25


def test_rotation_scored_only_where_estimated():
    seq = make_sequence(T=10)
    est = seq.gt.copy()
    est[:, 3:] = [0, 0, 0, 1.0]  # a placeholder rotation, far off the truth
    m, _ = evaluate_method(
        _Fixed("none", est, np.ones(10, bool), np.zeros(10, bool)), {"t": [seq]}, warmup=False
    )
    assert "none/t/ape_rot_deg_rmse" not in m and m["none/t/rot_fraction"] == 0.0
    rot = np.arange(10) < 4
    m, _ = evaluate_method(_Fixed("half", seq.gt, np.ones(10, bool), rot), {"t": [seq]})
    assert m["half/t/ape_rot_deg_rmse"] == pytest.approx(0.0, abs=1e-6)
    assert m["half/t/rot_fraction"] == pytest.approx(0.4)
    m, _ = evaluate_method(_Fixed("all", seq.gt, np.ones(10, bool)), {"t": [seq]})
    assert "all/t/rot_fraction" not in m and "all/t/ape_rot_deg_rmse" in m


def test_split_mostly_unestimated_is_flagged(caplog, capsys):
    from nrio.evaluation.report import print_table

    seq = make_sequence(T=10)
    valid = np.arange(10) < 4
    with caplog.at_level("WARNING", logger="nrio.evaluation"):
        m, _ = evaluate_method(_Fixed("few", seq.gt, valid), {"test": [seq]}, warmup=False)
    assert m["few/test/low_valid"] == 1
    assert any("estimated only 40.0 %" in r.getMessage() for r in caplog.records)
    m2, _ = evaluate_method(_Fixed("most", seq.gt, np.arange(10) < 5), {"test": [seq]})
    assert "most/test/low_valid" not in m2
    print_table({**m, **m2}, ["few", "most"], ["test"])
    out = capsys.readouterr().out
    assert "40.0% (!)" in out and "50.0% (!)" not in out
