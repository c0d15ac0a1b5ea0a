"""ULS-kNN: learns a pose-dependent range bias, stays causal, copes with missing pairs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from scipy.spatial.transform import Rotation

from nrio.baselines.knn import PoseBiasMap, ULSKnn
from nrio.baselines.uls import ULSCalib
from nrio.cli.eval import run
from nrio.config import config_dir
from nrio.data.folder import write_sequence
from nrio.data.synthetic import make_sequence
from nrio.evaluation.metrics import frame_errors
from nrio.geometry.poses import quat_to_yaw, tag_positions_w, yaw_to_quat
from nrio.lsq.uls import STATUS_DEGENERATE, STATUS_TOO_FEW, FrameSolver, solve_poses


def _on_track(seq, x, y, yaw, z=None, tilt=0.0, name=None):
    """``seq`` (from make_sequence) moved onto another trajectory, exact ranges recomputed."""
    T = len(x)
    t = np.arange(T) * 0.1
    if seq.meta.planar:
        pos = np.stack([x, y, np.full(T, seq.meta.height)], 1)
        quat = yaw_to_quat(yaw)
    else:
        pos = np.stack([x, y, z], 1)
        quat = Rotation.from_euler(
            "zyx", np.stack([yaw, tilt * np.sin(t), tilt * np.cos(1.3 * t)], 1)
        ).as_quat()
    gt = np.concatenate([pos, quat], 1)
    q = tag_positions_w(gt, seq.tags_b)
    ranges = np.linalg.norm(q[:, :, None] - seq.anchors_w[None, None], axis=-1)
    return dataclasses.replace(
        seq,
        name=name or seq.name,
        t=t,
        ranges=ranges,
        mask=np.ones(ranges.shape, dtype=bool),
        gt_t=t,
        gt=gt,
    )


def _lissajous(T, a, b, phase, planar=True):
    s = np.linspace(0, 2 * np.pi, T, endpoint=False)
    x = 2.5 * np.sin(a * s + phase)
    y = 2.0 * np.sin(b * s)
    yaw = 3.0 * np.sin(s + 0.3 * phase)  # heading sweeps +-3 rad, independent of the path
    z = None if planar else 1.0 + 0.3 * np.sin(2 * s)
    return x, y, yaw, z


def _bias(seq):
    """A smooth bias per pair that depends on position and heading (plus a constant)."""
    gt = seq.gt_at_steps()
    x, y, yaw = gt[:, 0, None, None], gt[:, 1, None, None], quat_to_yaw(gt[:, 3:])[:, None, None]
    i = np.arange(seq.num_tags)[None, :, None]
    j = np.arange(seq.num_anchors)[None, None, :]
    return (
        0.15
        + 0.02 * j
        + 0.08 * np.sin(0.6 * x + 0.6 * j) * np.cos(0.5 * y - 0.4 * i)
        + 0.05 * np.cos(yaw + 0.8 * j)
    )


def _scattered(T, seed, planar=True):
    """Random poses over the area (x, y, yaw and, for 6-DoF, z): dense training coverage."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-2.5, 2.5, T), rng.uniform(-2.0, 2.0, T)
    yaw = rng.uniform(-np.pi, np.pi, T)
    return x, y, yaw, None if planar else rng.uniform(0.7, 1.3, T)


def _biased(seq, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    err = _bias(seq) + noise * rng.standard_normal(seq.ranges.shape)
    return dataclasses.replace(seq, ranges=np.where(seq.mask, seq.ranges + err, 0.0))


def _xy_rmse(traj, seq):
    return float(np.sqrt(np.mean(frame_errors(traj, seq)["xy"] ** 2)))


@pytest.fixture(scope="module")
def planar_data():
    base = make_sequence(T=2, planar=True)
    # the map ignores time order, so scattered training poses are a valid (dense) training set
    train = [
        _biased(_on_track(base, *_scattered(3000, s), name=f"train{s}"), 0.01, s) for s in (1, 2)
    ]
    test = _biased(_on_track(base, *_lissajous(400, 2, 3, 0.5), name="test"), 0.01, 3)
    return train, test


def test_planar_bias_is_learned(planar_data):
    train, test = planar_data
    calib = ULSCalib(residual="range", bias_estimator="mean").fit(train)
    knn = ULSKnn(k=10, heading_scale=0.5, residual="range", bias_estimator="mean").fit(train)
    e_calib = _xy_rmse(calib.estimate(test), test)
    traj = knn.estimate(test)
    e_knn = _xy_rmse(traj, test)
    assert traj.valid.all()
    assert e_calib > 0.02  # the constant bias leaves the pose-dependent part
    assert e_knn < 0.35 * e_calib  # about 0.2: down to the noise floor
    # heading matters in this bias: ignoring it is much worse
    blind = ULSKnn(k=10, heading_scale=0.0, residual="range", bias_estimator="mean").fit(train)
    assert _xy_rmse(blind.estimate(test), test) > 2 * e_knn


def test_six_dof_bias_is_learned():
    base = make_sequence(T=2, planar=False)
    train = [
        _biased(_on_track(base, *_scattered(4000, s, False), tilt=0.05), 0.01, s) for s in (1, 2)
    ]
    test = _biased(_on_track(base, *_lissajous(200, 2, 3, 0.5, False), tilt=0.05), 0.01, 3)
    calib = ULSCalib(residual="range", bias_estimator="mean").fit(train)
    knn = ULSKnn(k=10, heading_scale=0.5, residual="range", bias_estimator="mean").fit(train)
    assert knn.map.use_z
    traj = knn.estimate(test)
    assert traj.valid.all()
    assert _xy_rmse(traj, test) < 0.5 * _xy_rmse(calib.estimate(test), test)


def test_causal(planar_data):
    train, test = planar_data
    knn = ULSKnn(k=10, heading_scale=0.5, residual="range").fit(train)
    k = 150
    ref = knn.estimate(test)
    rng = np.random.default_rng(0)
    ranges = test.ranges.copy()
    ranges[k + 1 :] += rng.uniform(-1, 1, ranges[k + 1 :].shape)
    mask = test.mask.copy()
    mask[k + 1 :] &= rng.random(mask[k + 1 :].shape) > 0.3
    other = knn.estimate(dataclasses.replace(test, ranges=ranges, mask=mask))
    np.testing.assert_array_equal(other.poses[: k + 1], ref.poses[: k + 1])
    np.testing.assert_array_equal(other.valid[: k + 1], ref.valid[: k + 1])
    assert not np.allclose(other.poses[k + 1 :], ref.poses[k + 1 :])


def test_invalid_frames_carry_previous_estimate(planar_data):
    train, test = planar_data
    knn = ULSKnn(k=10, heading_scale=0.5, residual="range").fit(train)
    mask = test.mask.copy()
    mask[50:53] = False  # no ranges at all
    mask[80, :, 1:] = False  # 3 ranges, all to anchor a0: degenerate
    mask[81, 1:] = False  # 6 ranges from one tag: yaw unobservable, degenerate
    traj = knn.estimate(dataclasses.replace(test, mask=mask))
    status = traj.info["status"]
    assert status[50] == STATUS_TOO_FEW and status[80] == status[81] == STATUS_DEGENERATE
    for k, last in ((50, 49), (51, 49), (52, 49), (80, 79), (81, 79)):
        assert not traj.valid[k]
        np.testing.assert_array_equal(traj.poses[k], traj.poses[last])
    assert traj.valid[53:80].all() and traj.valid[82:].all()
    assert _xy_rmse(traj, test) < 0.02


def test_start_and_restart_after_a_gap(planar_data):
    train, test = planar_data
    knn = ULSKnn(k=10, heading_scale=0.5, residual="range", reinit_after=1.0).fit(train)
    mask = test.mask.copy()
    mask[:3] = False  # nothing to start from: finite placeholder poses, flagged
    mask[100:130] = False  # 3 s without ranges: restart from ULS-calib of step 130
    traj = knn.estimate(dataclasses.replace(test, mask=mask))
    assert not traj.valid[:3].any() and not traj.valid[100:130].any()
    assert traj.valid[3:100].all() and traj.valid[130:].all()
    err = np.linalg.norm(traj.poses[:, :2] - test.gt[:, :2], axis=-1)
    assert err[3] < 0.03 and err[130] < 0.03


def test_missing_pairs_in_training_and_test(planar_data):
    train, test = planar_data
    # pair (t0, a2) never measured on the left half of the training area
    sparse = []
    for seq in train:
        mask = seq.mask.copy()
        mask[seq.gt[:, 0] < 0, 0, 2] = False
        sparse.append(dataclasses.replace(seq, mask=mask))
    knn = ULSKnn(k=10, heading_scale=0.5, residual="range", bias_estimator="mean").fit(sparse)
    assert np.isnan(knn.map.targets[:, knn.map.pairs[("t0", "a2")]]).any()
    mask = test.mask.copy()
    mask &= np.random.default_rng(4).random(mask.shape) > 0.2  # random gaps in the test
    test_gappy = dataclasses.replace(test, mask=mask)
    traj = knn.estimate(test_gappy)
    assert np.isfinite(traj.poses).all() and traj.valid.all()
    calib = ULSCalib(residual="range", bias_estimator="mean").fit(sparse)
    assert _xy_rmse(traj, test) < 0.5 * _xy_rmse(calib.estimate(test_gappy), test)


def test_query_averages_each_pair_over_the_neighbours_that_measured_it():
    seq = make_sequence(T=4, planar=True)
    gt = seq.gt.copy()
    gt[:, :2] = [[0, 0], [0.1, 0], [0.2, 0], [5, 5]]
    gt[:, 3:] = yaw_to_quat(np.zeros(4))
    seq = dataclasses.replace(seq, gt=gt)
    m = PoseBiasMap(k=3, heading_scale=0.0).fit([seq])
    targets = np.array([[1.0, np.nan, np.nan], [3.0, 2.0, np.nan], [5.0, 4.0, np.nan], [9, 9, 9]])
    targets = m.prepare(targets)
    fallback = np.array([-1.0, -1.0, -7.0])
    pose = np.array([0.1, 0, 1, 0, 0, 0, 1])
    np.testing.assert_allclose(m.query(pose, targets, fallback), [3.0, 3.0, -7.0])
    # inverse-distance weights; an exact match dominates
    m.weights = "distance"
    np.testing.assert_allclose(m.query(pose, targets, fallback)[0], 3.0, atol=1e-6)
    # beyond max_distance nothing is used: the fallback
    m.max_distance = 1e-3
    np.testing.assert_allclose(m.query(pose + [1, 0, 0, 0, 0, 0, 0], targets, fallback), fallback)


def test_unseen_pair_uses_zero_with_a_warning(planar_data):
    train, test = planar_data
    knn = ULSKnn(k=10, heading_scale=0.5, residual="range").fit(train)
    renamed = dataclasses.replace(test, anchor_ids=[*test.anchor_ids[:-1], "new"])
    with pytest.warns(UserWarning, match="no fitted bias"):
        traj = knn.estimate(renamed)
    assert traj.valid.all()


def test_needs_ground_truth_and_fit(planar_data):
    train, test = planar_data
    no_gt = dataclasses.replace(train[0], gt=None, gt_t=None)
    with pytest.raises(ValueError, match="ground truth"):
        ULSKnn().fit([train[1], no_gt])
    with pytest.raises(RuntimeError, match="fit"):
        ULSKnn().estimate(test)
    with pytest.raises(ValueError, match="weights"):
        ULSKnn(weights="gaussian")


@pytest.mark.parametrize("planar", [True, False])
@pytest.mark.parametrize(
    "residual,robust,scale",
    [("range", None, 0.1), ("squared", None, 0.1), ("range", "huber", 0.05)],
)
def test_frame_solver_matches_solve_poses(planar, residual, robust, scale):
    seq = make_sequence(T=12, planar=planar, noise=0.05, seed=3)
    mask = seq.mask & (np.random.default_rng(0).random(seq.mask.shape) > 0.2)
    init = seq.gt.copy()
    init[:, :2] += 0.2
    kw = dict(residual=residual, robust=robust, robust_scale=scale, tol=1e-14, step_tol=1e-10)
    res = solve_poses(
        *(torch.from_numpy(a) for a in (seq.ranges, mask, seq.anchors_w, seq.tags_b)),
        planar=planar,
        height=seq.meta.height,
        init=torch.from_numpy(init),
        **kw,
    )
    solver = FrameSolver(
        seq.anchors_w, seq.tags_b, planar=planar, height=seq.meta.height, max_dop=100.0, **kw
    )
    for k in range(len(seq)):
        pose, status, n, dop = solver.solve(seq.ranges[k], mask[k], init[k])
        assert status == int(res.status[k]) and n == int(res.num_ranges[k])
        np.testing.assert_allclose(pose[:3], res.poses[k, :3].numpy(), atol=1e-6)
        q_ref = res.poses[k, 3:].numpy()
        assert min(np.abs(pose[3:] - q_ref).max(), np.abs(pose[3:] + q_ref).max()) < 1e-5
        np.testing.assert_allclose(dop, float(res.dop[k]), rtol=1e-5)


def test_config_instantiates_and_runs(tmp_path):
    for i, name in enumerate(("a", "b", "c")):
        seq = make_sequence(T=40, planar=True, noise=0.02, seed=i, name=name)
        write_sequence(seq, tmp_path / "data" / name)
    overrides = ["method=uls_knn", "data=folder", f"data.root={tmp_path / 'data'}"]
    overrides += ["data.train=[a]", "data.val=[b]", "data.test=[c]"]
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("eval", overrides=overrides)
    method = instantiate(cfg.method)
    assert isinstance(method, ULSKnn) and method.name == "uls_knn" and method.needs_training
    metrics = run(cfg, tmp_path / "out")  # k exceeds the 40 training steps: all are used
    assert metrics["uls_knn/test/ape_xy_rmse"] < 0.05
    assert (tmp_path / "out" / "metrics.json").is_file()
