"""EKF-CV: converges on asynchronous one-tag and synchronous multi-tag ranges, gates outliers,
learns the range noise, holds the height of planar sequences, restarts after a lock-out,
validates its options, and runs through nrio-eval."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from nrio.baselines.ekf_cv import (
    EKFCV,
    ST_INIT,
    ST_LOST,
    ST_OK,
    ST_REINIT,
    multilaterate,
)
from nrio.baselines.uls import ULS, held_steps
from nrio.cli.eval import run
from nrio.config import config_dir
from nrio.data.folder import write_sequence
from nrio.data.synthetic import ANCHORS_BOX, make_sequence
from nrio.evaluation.metrics import frame_errors

ONE_TAG = np.zeros((1, 3))


def rmse(x):
    return float(np.sqrt(np.mean(np.asarray(x) ** 2)))


def polled(seq):
    """One range per step: the anchors polled in turn, one at each step time (an asynchronous
    radio); ground truth stays at the step times."""
    T, A = seq.num_steps, seq.num_anchors
    mask = np.zeros_like(seq.mask)
    mask[np.arange(T), 0, np.arange(T) % A] = True
    return dataclasses.replace(seq, mask=mask, ranges=np.where(mask, seq.ranges, 0.0))


def config_filter(sigma=0.05, **kw):
    """A filter with the range noise given (no training), the numpy loop unless told."""
    kw = {"backend": "numpy", **kw}
    return EKFCV(
        range_noise="config", range_sigma=sigma, range_sigma_per_m=0.0, range_bias=0.0, **kw
    )


def test_asynchronous_one_tag_converges():
    seq = polled(make_sequence(T=300, noise=0.05, seed=1, tags=ONE_TAG))
    traj = config_filter(accel_sigma=0.3).estimate(seq)
    assert (traj.info["num_ranges"] == 1).all()
    v = traj.valid
    assert v.mean() > 0.95 and not v[0]  # before the first window: invalid
    e = frame_errors(traj, seq)
    assert rmse(e["xy"][v]) < 0.1, rmse(e["xy"][v])
    assert rmse(e["xyz"][v]) < 0.2, rmse(e["xyz"][v])
    # Frames before the start carry ULS on the held ranges, valid where ULS is (the very
    # first step holds one range: invalid); no rotation is estimated.
    k0 = int(np.argmax(traj.info["status"] != ST_INIT))
    assert k0 > 1 and not v[0]
    uls = ULS(residual="range").estimate(held_steps(seq.time_slice(0, k0 + 1)))
    np.testing.assert_array_equal(traj.poses[:k0, :3], uls.poses[:k0, :3])
    np.testing.assert_array_equal(v[:k0], uls.valid[:k0])
    assert not traj.rot_valid.any()
    np.testing.assert_array_equal(traj.poses[:, 3:], np.tile([0.0, 0.0, 0.0, 1.0], (len(v), 1)))
    assert np.isnan(e["rot_deg"]).all()


def test_synchronous_multi_tag_with_learned_noise():
    train = make_sequence(T=150, noise=0.03, seed=2)
    seq = make_sequence(T=150, noise=0.03, seed=3)
    m = EKFCV(backend="numpy").fit([train])
    assert m.needs_training
    # The tags' offsets from their mean lever arm are part of the learned noise.
    assert 0.05 < m.noise.sigma < 0.3
    traj = m.estimate(seq)
    e = frame_errors(traj, seq)
    assert traj.valid.mean() > 0.95
    assert rmse(e["xy"][traj.valid]) < 0.1, rmse(e["xy"][traj.valid])
    k0 = int(np.argmax(traj.info["status"] != ST_INIT))  # its window's ranges went into it
    n = traj.info["num_used"] + traj.info["num_rejected"]
    np.testing.assert_array_equal(n[k0 + 1 :], traj.info["num_ranges"][k0 + 1 :])


def test_gate_rejects_an_outlier_range():
    seq = make_sequence(T=100, noise=0.05, seed=4, tags=ONE_TAG)
    k, j = 60, 2
    bad = seq.ranges.copy()
    bad[k, 0, j] += 5.0
    m = config_filter()
    clean = m.estimate(seq)
    gated = m.estimate(dataclasses.replace(seq, ranges=bad))
    assert gated.info["num_rejected"][k] == clean.info["num_rejected"][k] + 1
    # Rejected: the same estimate as without that range.
    mask = seq.mask.copy()
    mask[k, 0, j] = False
    dropped = m.estimate(dataclasses.replace(seq, mask=mask))
    np.testing.assert_allclose(gated.poses, dropped.poses, atol=1e-12)
    # Without the gate the outlier pulls the estimate.
    open_gate = config_filter(gate_prob=None).estimate(dataclasses.replace(seq, ranges=bad))
    assert np.abs(open_gate.poses[k, :3] - dropped.poses[k, :3]).max() > 0.02


def test_learned_noise_recovers_sigma_and_bias():
    seq = make_sequence(T=200, noise=0.08, seed=5, tags=ONE_TAG)
    biased = dataclasses.replace(seq, ranges=np.where(seq.mask, seq.ranges + 0.2, 0.0))
    m = EKFCV(backend="numpy").fit([biased])
    assert 0.065 < m.noise.sigma < 0.095, m.noise
    assert abs(m.noise.bias - 0.2) < 0.02, m.noise
    no_bias = EKFCV(learn_bias=False, backend="numpy").fit([seq])
    assert no_bias.noise.bias == 0.0 and 0.065 < no_bias.noise.sigma < 0.095
    # The learned bias is taken off the ranges: the estimate is as good as on unbiased ranges.
    e = frame_errors(m.estimate(biased), seq)
    assert rmse(e["xy"][10:]) < 0.1


def test_planar_keeps_the_height():
    seq = polled(make_sequence(T=200, planar=True, noise=0.05, seed=6, height=1.3, tags=ONE_TAG))
    traj = config_filter().estimate(seq)
    np.testing.assert_array_equal(traj.poses[:, 2], 1.3)
    assert np.allclose(traj.info["velocity"][:, 2], 0.0)
    assert rmse(frame_errors(traj, seq)["xy"][traj.valid]) < 0.1
    # Several tags: the reference point sits at the height plus the tags' mean lever arm z.
    multi = make_sequence(T=60, planar=True, noise=0.02, seed=7, height=0.8)
    traj = config_filter(sigma=0.1).estimate(multi)
    np.testing.assert_allclose(traj.poses[:, 2], 0.8, atol=1e-12)


def test_restarts_after_a_lock_out():
    seq = make_sequence(T=200, noise=0.03, seed=8, tags=ONE_TAG)
    # From step 100 on the ranges are those of a body moved 6 m along x: nearly every range
    # fails the gate until the filter restarts from a multilateration of the new ranges, once
    # 90 % of the ranges of the last second were rejected.
    k = 100
    moved = seq.gt.copy()
    moved[k:, 0] += 6.0
    true = np.linalg.norm(moved[:, None, :3] - seq.anchors_w[None], axis=-1)
    ranges = seq.ranges.copy()
    ranges[k:, 0] = true[k:] + (seq.ranges[k:, 0] - np.linalg.norm(
        seq.gt[k:, None, :3] - seq.anchors_w[None], axis=-1
    ))  # fmt: skip
    jumped = dataclasses.replace(seq, ranges=ranges, gt=moved)
    traj = config_filter(reinit_after=1.0).estimate(jumped)
    st = traj.info["status"]
    assert (st == ST_REINIT).sum() == 1
    k_re = int(np.argmax(st == ST_REINIT))
    assert 0.7 <= jumped.t[k_re] - jumped.t[k] <= 1.6
    assert not traj.valid[k_re] and (st[k:k_re] != ST_LOST).any()
    assert (st[k_re + 1 :] == ST_OK).all() and traj.valid[k_re + 1 :].all()
    e = frame_errors(traj, jumped)
    assert rmse(e["xyz"][k_re + 10 :]) < 0.1


def test_never_enough_anchors_is_invalid_throughout():
    seq = make_sequence(T=30, noise=0.01, seed=9, tags=ONE_TAG)
    mask = seq.mask.copy()
    mask[:, :, 3:] = False  # three anchors: not enough for a 3-D start
    traj = config_filter().estimate(dataclasses.replace(seq, mask=mask))
    assert not traj.valid.any() and np.isfinite(traj.poses).all()
    assert (traj.info["status"] == ST_INIT).all()


def test_multilaterate_recovers_a_point_and_drops_an_outlier():
    p = np.array([0.5, -1.0, 1.2])
    z = np.linalg.norm(p - ANCHORS_BOX, axis=1)
    start = ANCHORS_BOX.mean(axis=0) - [0.0, 0.0, 1.0]
    q, cov, rms = multilaterate(z, ANCHORS_BOX, start)
    np.testing.assert_allclose(q, p, atol=1e-6)
    assert rms < 1e-6 and np.isfinite(cov).all()
    z[1] += 3.0  # an outlier: dropped
    q, _, rms = multilaterate(z, ANCHORS_BOX, start)
    np.testing.assert_allclose(q, p, atol=1e-6)
    assert rms < 1e-6
    q2, _, _ = multilaterate(z, ANCHORS_BOX, np.array([0.0, 0.0, 1.2]), free=2)
    assert q2[2] == 1.2 and np.abs(q2[:2] - p[:2]).max() < 1e-6


@pytest.mark.parametrize(
    "kw, key",
    [
        ({"range_noise": "fitted"}, "range_noise"),
        ({"accel_sigma": 0.0}, "accel_sigma"),
        ({"huber": -1.0}, "huber"),
        ({"gate_prob": 0.0}, "gate_prob"),
        ({"pair_bias": "mode"}, "pair_bias"),
        ({"lever_arm": "tilted"}, "lever_arm"),
        ({"backend": "gpu"}, "backend"),
        ({"reinit_after": 0}, "reinit_after"),
        ({"init": {"windw": 1.0}}, "windw"),
    ],
)
def test_bad_option_raises_naming_it(kw, key):
    with pytest.raises(ValueError, match=key):
        EKFCV(**kw)


def test_training_needs():
    assert not config_filter().needs_training
    assert config_filter(pair_bias="median").needs_training
    with pytest.raises(RuntimeError, match="fit"):
        EKFCV().estimate(make_sequence(T=10))


def test_numba_loop_matches_numpy():
    seq = polled(make_sequence(T=80, noise=0.05, seed=10, tags=ONE_TAG))
    a = config_filter(backend="numpy").estimate(seq)
    b = config_filter(backend="numba").estimate(seq)
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-9)
    np.testing.assert_array_equal(a.info["status"], b.info["status"])
    np.testing.assert_allclose(a.info["cov"], b.info["cov"], atol=1e-12)


def test_nrio_eval_runs_ekf_cv(tmp_path):
    root = tmp_path / "dataset"
    for i, name in enumerate(("a", "b", "c")):
        write_sequence(make_sequence(T=60, planar=True, noise=0.02, seed=i, name=name), root / name)
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose(
            "eval",
            overrides=[
                "method=ekf_cv",
                "method.backend=numpy",
                "data=folder",
                f"data.root={root}",
                "data.train=[a]",
                "data.val=[b]",
                "data.test=[c]",
            ],
        )
    metrics = run(cfg, tmp_path / "run")
    assert json.loads((tmp_path / "run" / "metrics.json").read_text()) == metrics
    assert metrics["ekf_cv/test/ape_xy_rmse"] < 0.1, metrics["ekf_cv/test/ape_xy_rmse"]
    assert (tmp_path / "run" / "trajectories" / "ekf_cv" / "test" / "c.tum").is_file()
