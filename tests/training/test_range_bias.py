"""``range_bias``: per tag-anchor pair biases (and, ``installation``, the anchors' positions)
fitted on the train split and removed from every range the models read, in training, the online
passes, nrio-predict and the Localizer."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from nrio.cli import predict, train
from nrio.config import config_dir
from nrio.config_schema import ConfigError
from nrio.data.folder import read_sequence, write_sequence
from nrio.data.synthetic import make_sequence
from nrio.geometry.poses import tag_positions_w
from nrio.localizer import Localizer, load_model
from nrio.lsq.bias import PairBias, range_errors
from nrio.training.online import run_online
from nrio.training.prepare import prepare_sequence
from tests.training.test_localizer_predict import _train_overrides, stream

# the installation's constant bias per pair (m), the same in every sequence, as real hardware
BIAS = 0.05 + 0.25 * np.random.default_rng(7).random((3, 6))
# the surveyed anchors' errors (m): surveyed = true + SURVEY
SURVEY = 0.08 * np.random.default_rng(8).standard_normal((6, 3))


def _biased(seed: int, name: str, survey: bool = False, T: int = 80):
    """A sequence whose ranges carry BIAS; with ``survey`` its anchors are given with SURVEY's
    errors (the ranges stay those of the true anchors)."""
    seq = make_sequence(T=T, planar=False, noise=0.01, seed=seed, name=name, with_imu=True)
    seq.imu[:, 2] += 9.81
    assert seq.ranges.shape[1:] == BIAS.shape
    anchors = seq.anchors_w + SURVEY if survey else seq.anchors_w
    return dataclasses.replace(
        seq, ranges=np.where(seq.mask, seq.ranges + BIAS, 0.0), anchors_w=anchors
    )


def _overrides(root: Path, *extra: str) -> list[str]:
    return [*_train_overrides(root), *extra]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("biased")
    for i, name in enumerate(("a", "b", "c")):
        write_sequence(_biased(i, name, survey=True), root / name)
    run_dir = tmp_path_factory.mktemp("run")
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        # as experiment=outdoor model=ir_ulsg: the calibration and the Gauss-Newton input
        cfg = compose(
            "train",
            overrides=_overrides(root, "range_bias=installation", "model.prior_gn_step=true"),
        )
    metrics = train.run(cfg, run_dir)
    return root, run_dir, metrics


def test_pair_bias_records_round_trip_and_correct_a_copy():
    seq = _biased(0, "a")
    bias = PairBias("mean").fit([seq])
    np.testing.assert_allclose(bias.table(seq), BIAS, atol=0.01)
    back = PairBias.from_records(bias.to_records())
    np.testing.assert_array_equal(back.table(seq), bias.table(seq))
    fixed = bias.corrected(seq)
    assert fixed is not seq and np.abs(seq.ranges - fixed.ranges).max() > 0.05
    np.testing.assert_array_equal(fixed.ranges[~seq.mask], 0.0)
    assert PairBias.from_records(None) is None
    with pytest.raises(ValueError, match="range_bias"):
        PairBias.from_records([["t0", "a0"]])
    with pytest.warns(UserWarning, match="no fitted bias"):
        table = bias.table_for(["t0", "new_tag"], seq.anchor_ids)
    assert (table[1] == 0).all()


def test_installation_fits_the_anchors_survey_errors_and_the_pair_biases():
    # 22 s: a full circle, so that every anchor is seen from every side
    seqs = [_biased(i, n, survey=True, T=220) for i, n in enumerate("abc")]
    mean = PairBias("mean").fit(seqs)
    inst = PairBias("installation").fit(seqs)
    offsets = inst.anchor_offsets_for(seqs[0].anchor_ids)
    # true = surveyed + offset; the circle's heights vary by 0.6 m only, so the offsets'
    # components along the mean anchor-to-tag directions trade against the pair biases to 2 cm
    np.testing.assert_allclose(offsets, -SURVEY, atol=0.03)
    np.testing.assert_allclose(inst.table(seqs[0]), BIAS, atol=0.03)

    def residual(bias):  # RMS of the corrected ranges against the corrected geometry
        out = []
        for seq in seqs:
            fixed = bias.corrected(seq)
            out.append(range_errors(fixed)[seq.mask])
        return float(np.sqrt(np.mean(np.concatenate(out) ** 2)))

    assert residual(inst) < 0.02 < residual(mean)  # noise 0.01 m; a constant cannot fit
    moved = inst.corrected(seqs[0])
    np.testing.assert_allclose(moved.anchors_w, seqs[0].anchors_w + offsets)
    back = PairBias.from_records(inst.to_records())
    np.testing.assert_array_equal(back.table(seqs[0]), inst.table(seqs[0]))
    np.testing.assert_array_equal(back.anchor_offsets_for(seqs[0].anchor_ids), offsets)
    assert mean.anchor_offsets_for(seqs[0].anchor_ids).any() == False  # noqa: E712
    with pytest.raises(ValueError, match="range_bias anchors"):
        PairBias.from_records({"pairs": [], "anchors": [["a0", 0.1]]})
    with pytest.raises(ValueError, match="installation"):
        PairBias("nearest")


def test_installation_keeps_an_anchor_seen_from_one_direction_at_its_survey():
    """An offset the ranges cannot tell from the pair biases stays 0 (the prior), not noise."""
    seq = _biased(0, "a", survey=True)
    far = dataclasses.replace(seq, anchors_w=seq.anchors_w.copy())
    far.anchors_w[0] = far.anchors_w[0] + np.array([500.0, 0.0, 0.0])
    far = dataclasses.replace(
        far, ranges=np.where(far.mask, range_errors(far) * 0 + _true_ranges(far) + 0.1, 0.0)
    )
    inst = PairBias("installation").fit([far])
    assert abs(inst.anchor_offsets_for(far.anchor_ids)[0, 0]) < 0.01


def _true_ranges(seq):
    q = tag_positions_w(seq.gt_at_steps(), seq.tags_b)
    return np.linalg.norm(q[:, :, None, :] - seq.anchors_w[None, None], axis=-1)


def test_prepared_ranges_and_uls_prior_read_the_corrected_ranges():
    seq = _biased(0, "a")
    bias = PairBias("mean").fit([seq])
    raw, fixed = prepare_sequence(seq), prepare_sequence(seq, range_bias=bias)
    diff = (raw["ranges"] - fixed["ranges"]).double().numpy()
    np.testing.assert_allclose(
        diff[seq.mask], np.broadcast_to(bias.table(seq), diff.shape)[seq.mask], atol=1e-5
    )
    gt = torch.from_numpy(seq.gt_at_steps()[:, :3]).float()
    err = lambda p: (p["uls_pos_w"][:, :3].float() - gt).norm(dim=-1).mean()  # noqa: E731
    assert err(fixed) < 0.5 * err(raw)  # the ULS prior too sees unbiased ranges


def test_the_checkpoint_carries_the_table_and_predict_applies_it(trained, tmp_path):
    root, run_dir, metrics = trained
    ckpt = run_dir / "checkpoints" / "last.ckpt"
    _, info = load_model(ckpt)
    bias = PairBias.from_records(info["range_bias"])
    seq = read_sequence(root / "a")  # data.train
    fitted = PairBias("installation").fit([seq])
    np.testing.assert_allclose(bias.table(seq), fitted.table(seq), atol=1e-12)
    offsets = bias.anchor_offsets_for(seq.anchor_ids)
    np.testing.assert_allclose(offsets, fitted.anchor_offsets_for(seq.anchor_ids), atol=1e-12)
    assert np.abs(offsets).max() > 0.02
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("predict", overrides=[f"ckpt={ckpt}", f"data.root={root}", "data.test=[c]"])
    again = predict.run(cfg, tmp_path)
    assert json.loads((run_dir / "metrics.json").read_text())["ir_ulsg/test/ape_xyz_rmse"] == (
        pytest.approx(again["ir_ulsg/test/ape_xyz_rmse"], abs=1e-6)
    )


def test_localizer_needs_the_ids_and_then_streams_the_offline_poses(trained):
    root, run_dir, _ = trained
    ckpt = run_dir / "checkpoints" / "last.ckpt"
    seq = read_sequence(root / "c")
    with pytest.raises(ValueError, match="tag_ids and anchor_ids"):
        Localizer.from_checkpoint(ckpt, seq.anchors_w, seq.tags_b)
    model, info = load_model(ckpt)
    bias = PairBias.from_records(info["range_bias"])
    offline, _ = run_online(model, prepare_sequence(seq, info["prior_uls"], range_bias=bias))
    loc = Localizer.from_checkpoint(
        ckpt,
        seq.anchors_w,
        seq.tags_b,
        seq.tag_ids,
        seq.anchor_ids,
    )
    np.testing.assert_allclose(stream(loc, seq), offline, atol=2e-4)


def test_a_bad_value_names_the_key(tmp_path):
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("train", overrides=_overrides(tmp_path, "range_bias=median_of_means"))
    with pytest.raises(ConfigError, match="range_bias"):
        train.run(cfg, tmp_path / "run")
