"""Step assembly from asynchronous ranges (`nrio.data.steps`) and its data options."""

import dataclasses
import logging

import numpy as np
import pytest
import torch

from nrio.baselines.uls import ULS
from nrio.data.folder import read_split, write_sequence
from nrio.data.splits import load_splits
from nrio.data.steps import RangeHold, assemble_steps, resample, step_fill, step_times
from nrio.data.synthetic import make_sequence, round_robin
from nrio.evaluation.runner import evaluate_method


def test_step_times_on_the_grid():
    np.testing.assert_allclose(step_times(0.03, 0.52, 10), [0.1, 0.2, 0.3, 0.4, 0.5])
    np.testing.assert_allclose(step_times(0.0, 0.2, 10), [0.0, 0.1, 0.2])


def test_synchronous_sequence_at_its_own_steps_is_unchanged_and_solves_alike():
    seq = make_sequence(T=40, noise=0.02)
    same = assemble_steps(seq, seq.t, max_age_s=1e-6)
    np.testing.assert_array_equal(same.ranges, seq.ranges)
    np.testing.assert_array_equal(same.mask, seq.mask)
    a = ULS().estimate(seq)
    b = ULS().estimate(same)
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-9)
    np.testing.assert_array_equal(a.valid, b.valid)


def test_causal_hold_takes_the_latest_range_within_its_age():
    seq = make_sequence(T=5, anchors=np.eye(3) * 5 + 1.0, tags=np.zeros((1, 3)))
    t = np.array([0.0, 0.1, 0.35, 0.5, 1.2])
    ranges = np.zeros((5, 1, 3))
    mask = np.zeros((5, 1, 3), dtype=bool)
    for k, (j, r) in enumerate([(0, 1.0), (1, 2.0), (0, 3.0), (2, 4.0), (1, 5.0)]):
        ranges[k, 0, j], mask[k, 0, j] = r, True
    raw = dataclasses.replace(seq, t=t, ranges=ranges, mask=mask)
    out = assemble_steps(raw, np.array([0.3, 0.5, 0.6]), max_age_s=0.25)
    # at 0.3: anchor 0's 1.0 is 0.3 s old (too old), anchor 1's 2.0 is 0.2 s old
    np.testing.assert_array_equal(out.mask[:, 0], [[0, 1, 0], [1, 0, 1], [1, 0, 1]])
    np.testing.assert_array_equal(out.ranges[1, 0], [3.0, 0.0, 4.0])
    # the streaming form gives the same steps
    hold = RangeHold(1, 3, max_age_s=0.25)
    k = 0
    for ts, want_r, want_m in zip([0.3, 0.5, 0.6], out.ranges, out.mask, strict=True):
        while k < len(t) and t[k] <= ts:
            hold.add(t[k], ranges[k], mask[k])
            k += 1
        r, m = hold.step(ts)
        np.testing.assert_array_equal(m, want_m)
        np.testing.assert_array_equal(r, want_r)


def test_round_robin_one_tag_resampled_solves_where_raw_steps_cannot():
    base = make_sequence(T=60, tags=np.zeros((1, 3)))
    raw = round_robin(base)
    assert step_fill(raw.t, raw.mask) == pytest.approx(1 / raw.num_anchors)
    m_raw, _ = evaluate_method(ULS(), {"test": [raw]}, warmup=False)
    assert m_raw["uls/test/valid_fraction"] == 0.0 and m_raw["uls/test/low_valid"] == 1
    steps = resample(raw, hz=10.0, max_age_s=0.15)
    assert step_fill(steps.t, steps.mask) == 1.0
    m, _ = evaluate_method(ULS(), {"test": [steps]}, warmup=False)
    assert m["uls/test/valid_fraction"] > 0.95
    # ranges up to one polling cycle old at < 0.5 m/s: centimetres
    assert m["uls/test/ape_xy_rmse"] < 0.05


def test_load_report_warns_about_asynchronous_ranges_unless_resampled(tmp_path, caplog):
    raw = round_robin(make_sequence(T=30, tags=np.zeros((1, 3)), name="rr"))
    write_sequence(raw, tmp_path / "rr")
    with caplog.at_level(logging.WARNING, logger="nrio.data"):
        read_split(tmp_path, ["rr"], cache=False)
    assert any("data.resample_hz" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="nrio.data"):
        cfg = {"root": str(tmp_path), "test": ["rr"], "resample_hz": 10, "cache": False}
        seqs = load_splits(cfg, ("test",))["test"]
    assert not any("data.resample_hz" in r.getMessage() for r in caplog.records)
    assert any("assembled" in r.getMessage() for r in caplog.records)
    assert np.allclose(np.diff(seqs[0].t), 0.1)


def test_synchronous_data_gives_no_warning(tmp_path, caplog):
    write_sequence(make_sequence(T=30, name="s"), tmp_path / "s")
    with caplog.at_level(logging.WARNING, logger="nrio.data"):
        read_split(tmp_path, ["s"], cache=False)
    assert not any("asynchronous" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize(
    "hz, age, key", [(0, 0.2, "data.resample_hz"), ("x", 0.2, "data.resample_hz"), (10, -1, "age")]
)
def test_bad_options_are_named(tmp_path, hz, age, key):
    write_sequence(make_sequence(T=5, name="s"), tmp_path / "s")
    cfg = {"root": str(tmp_path), "test": ["s"], "resample_hz": hz, "resample_max_age_s": age}
    with pytest.raises(ValueError, match=key):
        load_splits(cfg, ("test",))


def test_train_and_val_keep_the_steps_their_ground_truth_covers(tmp_path):
    seq = make_sequence(T=40, name="p")
    partial = dataclasses.replace(seq, gt_t=seq.gt_t[5:], gt=seq.gt[5:])
    write_sequence(partial, tmp_path / "p")
    cfg = {"root": str(tmp_path), "train": ["p"], "val": ["p"], "test": ["p"], "cache": False}
    data = load_splits(cfg)
    assert len(data["train"][0]) == 35 and len(data["val"][0]) == 35
    assert len(data["test"][0]) == 40  # scored where covered, estimated everywhere
    assert torch.is_tensor(torch.from_numpy(data["train"][0].gt_at_steps()))
