"""ESKF: beats ULS with the IMU, gates outliers, copes with anchors coming and going, is
consistent on Gaussian data, restarts after a divergence, and runs through nrio-eval."""

from __future__ import annotations

import dataclasses
import json
from functools import cache

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from scipy.stats import chi2

from nrio.baselines.eskf import (
    ESKF,
    ST_OK,
    ErrorStateKF,
    ImuNoise,
    UpdateStats,
    fit_range_noise,
    gaussian_scene,
    pose_nees,
)
from nrio.baselines.uls import ULS
from nrio.cli.eval import run
from nrio.config import config_dir
from nrio.data.folder import write_sequence
from nrio.evaluation.metrics import frame_errors
from nrio.lsq.bias import PairBias
from nrio.sim.generate import Simulator, load_scene_config

torch.set_num_threads(1)


def rmse(x):
    return float(np.sqrt(np.mean(x**2)))


@cache
def outdoor(duration: float = 20.0, split: str = "test"):
    """A short outdoor flight (full channel: pair biases, multipath, packet loss)."""
    cfg = load_scene_config(
        "outdoor", {"splits": {s: {"count": 1, "duration": duration} for s in ("train", "test")}}
    )
    return Simulator(cfg, seed=0).sequence(split, 0).sequence


def with_ranges(seq, ranges=None, mask=None):
    return dataclasses.replace(
        seq,
        ranges=seq.ranges.copy() if ranges is None else ranges,
        mask=seq.mask.copy() if mask is None else mask,
    )


def test_eskf_beats_uls_on_a_short_flight():
    seq = outdoor()
    traj = ESKF().estimate(seq)
    assert np.isfinite(traj.poses).all() and traj.valid.mean() > 0.95
    e, eu = frame_errors(traj, seq), frame_errors(ULS(residual="range").estimate(seq), seq)
    assert rmse(e["xyz"]) < 0.8 * rmse(eu["xyz"]), (rmse(e["xyz"]), rmse(eu["xyz"]))
    assert rmse(e["xy"]) < rmse(eu["xy"])
    assert (traj.info["status"] == ST_OK).mean() > 0.9


def test_gate_rejects_an_injected_outlier():
    seq = outdoor()
    k = 200  # well after the start
    i, j = np.argwhere(seq.mask[k])[0]
    bad = seq.ranges.copy()
    bad[k, i, j] += 5.0
    clean = ESKF().estimate(seq)
    gated = ESKF().estimate(with_ranges(seq, bad))
    assert gated.info["num_rejected"][k] == clean.info["num_rejected"][k] + 1
    # Rejected: the same estimate as without that range.
    mask = seq.mask.copy()
    mask[k, i, j] = False
    np.testing.assert_allclose(
        gated.poses, ESKF().estimate(with_ranges(seq, mask=mask)).poses, atol=1e-9
    )
    # Without gate and Huber weight the outlier drags the estimate.
    plain = ESKF(gate_prob=None, huber=None)
    jump = np.abs(
        plain.estimate(with_ranges(seq, bad)).poses[k, :3] - plain.estimate(seq).poses[k, :3]
    )
    assert jump.max() > 0.02


def test_anchors_leaving_and_entering():
    seq = outdoor()
    mask = seq.mask.copy()
    mask[100:160, :, 2:] = False  # two of four anchors leave for 3 s ...
    mask[160:170] = False  # ... then every anchor for 0.5 s (IMU only) ...
    mask[170:, :, 0] = False  # ... and anchor 0 stays away while 2, 3 come back
    traj = ESKF().estimate(with_ranges(seq, mask=mask))
    assert np.isfinite(traj.poses).all() and traj.valid.all()
    assert (traj.info["num_used"][160:170] == 0).all()
    assert (traj.info["num_used"][175:] > 6).mean() > 0.9
    e = frame_errors(traj, seq)
    eu = frame_errors(ULS(residual="range").estimate(with_ranges(seq, mask=mask)), seq)
    assert rmse(e["xyz"][160:170]) < 1.0  # 0.5 s on the IMU alone
    assert rmse(e["xyz"][100:]) < rmse(eu["xyz"][100:]), (
        rmse(e["xyz"][100:]),
        rmse(eu["xyz"][100:]),
    )


def test_a_sequence_without_imu_is_refused_by_name():
    seq = dataclasses.replace(outdoor(), imu=None, imu_t=None, name="no_imu_seq")
    with pytest.raises(ValueError, match="no_imu_seq"):
        ESKF().estimate(seq)


def test_batch_and_sequential_updates_agree_without_gating():
    seq = outdoor().time_slice(0, 120)
    a = ESKF(gate_prob=None, huber=None, update="batch").estimate(seq)
    b = ESKF(gate_prob=None, huber=None, update="sequential").estimate(seq)
    np.testing.assert_allclose(a.poses[:, :3], b.poses[:, :3], atol=1e-8)
    np.testing.assert_allclose(a.info["cov_pose"], b.info["cov_pose"], atol=1e-10)


def test_update_fuses_exactly_like_the_textbook_kalman_gain():
    rng = np.random.default_rng(0)
    kf = ErrorStateKF(ImuNoise(), gate_prob=None)
    A = rng.standard_normal((15, 15))
    P = A @ A.T * 1e-2 + np.eye(15) * 1e-3
    kf.P = P.copy()
    H6 = rng.standard_normal((9, 6))
    e, r = rng.standard_normal(9) * 0.1, np.full(9, 0.01)
    kf.update(H6, e, r)
    H = np.zeros((9, 15))
    H[:, :6] = H6
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + np.diag(r))
    np.testing.assert_allclose(kf.P, P - K @ H @ P, atol=1e-12)
    np.testing.assert_allclose(kf.p, (K @ e)[:3], atol=1e-12)


def test_restart_after_a_divergence_flags_frames_and_never_returns_nan():
    class Failing(ErrorStateKF):
        calls = 0

        def update(self, *a, **kw):
            Failing.calls += 1
            if Failing.calls == 150:
                return UpdateStats(ok=False)
            return super().update(*a, **kw)

    class FailOnce(ESKF):
        def make_filter(self, seq=None):
            return Failing(self.imu, 9.81, self.gate_prob, self.huber, self.update)

    seq = outdoor()
    traj = FailOnce().estimate(seq)
    assert np.isfinite(traj.poses).all()
    bad = np.nonzero(~traj.valid)[0]
    assert len(bad) >= 1 and (traj.info["status"][bad] >= 3).all()
    assert traj.valid[bad.max() + 1 :].all()
    assert rmse(frame_errors(traj, seq)["xyz"][bad.max() + 40 :]) < 0.8


def test_learned_range_noise_recovers_sigma_and_bias():
    rng = np.random.default_rng(1)
    d = rng.uniform(1, 40, 20000)
    res = 0.1 + np.sqrt(0.05**2 + (0.004 * d) ** 2) * rng.standard_normal(len(d))
    res[:1000] += rng.exponential(0.8, 1000)  # NLOS: the robust fit ignores them
    n = fit_range_noise(res, d)
    assert n.bias == pytest.approx(0.1, abs=0.01)
    assert n.sigma == pytest.approx(0.05, abs=0.01)
    assert n.sigma_per_m == pytest.approx(0.004, abs=0.001)
    m = ESKF(range_noise="learned").fit([outdoor()])
    assert 0.03 < m.noise.sigma < 0.2 and 0.0 < m.noise.bias < 0.3


def test_pair_biases_are_fitted_on_the_train_split_and_removed_before_filtering():
    """``pair_bias``: the same filter as one learned and run on ranges corrected by hand with
    `PairBias` (ULS start included); the common bias is gone with the pair biases. (Outdoors,
    on the 8 decision flights, xyz 0.469 -> 0.377 m: docs/eskf.md.)"""
    train, test = outdoor(20.0, "train"), outdoor(20.0)
    calib = ESKF(range_noise="learned", pair_bias="mean")
    assert calib.needs_training
    with pytest.raises(RuntimeError, match="fit"):
        calib.estimate(test)
    calib.fit([train])
    bias = PairBias("mean").fit([train])
    by_hand = ESKF(range_noise="learned").fit([bias.corrected(train)])
    np.testing.assert_array_equal(
        calib.estimate(test).poses, by_hand.estimate(bias.corrected(test)).poses
    )
    plain = ESKF(range_noise="learned").fit([train])
    assert abs(calib.noise.bias) < 0.2 * plain.noise.bias
    assert not np.array_equal(calib.estimate(test).poses, plain.estimate(test).poses)


def test_nees_is_consistent_on_gaussian_data():
    """A small Monte-Carlo (5 runs x 10 s) of the 20-run check in bench/eskf.py."""
    sim = Simulator(gaussian_scene(duration=10.0, count=5, sigma=0.05), seed=0)
    m = ESKF(range_sigma=0.05, range_sigma_per_m=0.0, range_bias=0.0, gate_prob=None, huber=None)
    nees = np.array(
        [
            pose_nees(m.estimate(s), s)[0]
            for s in (sim.sequence("test", i).sequence for i in range(5))
        ]
    )
    avg = np.nanmean(nees[:, 40:], axis=0)  # after the 1 s start
    lo, hi = chi2.ppf([0.025, 0.975], 3 * len(nees)) / len(nees)
    inside = np.mean((avg > lo) & (avg < hi))
    assert inside > 0.6, inside
    assert 1.5 < np.nanmean(avg) < 5.0


def test_nrio_eval_method_eskf_writes_metrics(tmp_path):
    cfg = load_scene_config(
        "outdoor", {"splits": {s: {"count": 1, "duration": 8.0} for s in ("train", "val", "test")}}
    )
    sim = Simulator(cfg, seed=0)
    root = tmp_path / "data"
    for split in ("train", "val", "test"):
        write_sequence(sim.sequence(split, 0).sequence, root / split)
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(
            "eval",
            overrides=[
                "method=eskf",
                "method.range_noise=learned",
                "data=folder",
                f"data.root={root}",
                "data.train=[train]",
                "data.val=[val]",
                "data.test=[test]",
            ],
        )
    metrics = run(cfg, tmp_path / "run")
    assert json.loads((tmp_path / "run" / "metrics.json").read_text()) == metrics
    assert np.isfinite(metrics["eskf/test/ape_xyz_rmse"]) and "eskf/val/val/ape_xy_rmse" in metrics


def test_propagation_follows_a_noiseless_imu():
    """The simulator's ideal IMU integrated from the true start state stays on the trajectory."""
    from scipy.spatial.transform import Rotation

    from nrio.baselines.eskf import prepare
    from nrio.sim.imu import ideal_imu

    cfg = load_scene_config("outdoor", {"splits": {"test": {"count": 1, "duration": 10.0}}})
    sim = Simulator(cfg, seed=0).sequence("test", 0)
    seq = dataclasses.replace(sim.sequence, imu=ideal_imu(sim.motion, sim.sequence.imu_t))
    prep = prepare(seq)
    kf = ErrorStateKF(ImuNoise())
    start = sim.motion.poses(seq.t[:1])[0]
    v0 = sim.motion.velocity(seq.t[:1])[0]
    kf.reset(
        start[:3], v0, Rotation.from_quat(start[3:]).as_matrix(), [0, 0, 0], [0, 0, 0], np.eye(15)
    )
    for k in range(1, len(seq.t)):
        s = slice(prep.seg_idx[k - 1], prep.seg_idx[k])
        kf.propagate(prep.seg_f[s], prep.seg_w[s], prep.seg_dt[s], prep.seg_rem[s])
    end = sim.motion.poses(seq.t[-1:])[0]
    assert np.abs(kf.p - end[:3]).max() < 2e-3
    err = Rotation.from_quat(end[3:]).inv() * Rotation.from_matrix(kf.R)
    assert np.degrees(err.magnitude()) < 1e-2


@cache
def indoor_one_tag(duration: float = 30.0):
    """A short simulated indoor run (planar trolley, IMU) seen by its first tag alone."""
    cfg = load_scene_config(
        "indoor", {"splits": {s: {"count": 1, "duration": duration} for s in ("train", "test")}}
    )
    seq = Simulator(cfg, seed=0).sequence("test", 0).sequence
    return dataclasses.replace(
        seq,
        tag_ids=seq.tag_ids[:1],
        tags_b=seq.tags_b[:1],
        ranges=seq.ranges[:, :1],
        mask=seq.mask[:, :1],
    )


@pytest.mark.parametrize("asynchronous", [False, True])
def test_one_tag_starts_from_a_yaw_hypothesis_and_tracks(asynchronous, caplog):
    """One tag fixes no yaw: the start waits for motion and picks the yaw hypothesis whose
    ranges fit best; with the ranges polled one anchor at a time it fuses each as it comes."""
    from nrio.data.synthetic import round_robin

    seq = indoor_one_tag()
    if asynchronous:
        rr = round_robin(seq, per_anchor_hz=5.0)
        noise = 0.03 * np.random.default_rng(0).standard_normal(rr.ranges.shape)
        seq = with_ranges(rr, np.where(rr.mask, rr.ranges + noise, 0.0), rr.mask)
    with caplog.at_level("INFO", logger="nrio.eskf"):
        traj = ESKF().estimate(seq)
    assert "no yaw from the tags" in caplog.text
    err = frame_errors(traj, seq)
    on = traj.info["status"] == ST_OK
    assert on.mean() > 0.6 and traj.rot_valid[on].all()
    assert rmse(err["xy"][on]) < 0.15
    assert rmse(err["rot_deg"][on]) < 10.0
