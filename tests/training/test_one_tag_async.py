"""A recording of the kind most UWB robots make, end to end: one tag, ranges polled one anchor
at a time, ground truth that starts late. nrio-train assembles steps (data.resample_hz), the
graph model trains and runs with one tag, no rotation is scored, and the checkpoint carries the
step assembly to nrio-predict."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from nrio.cli import predict, train
from nrio.config import config_dir
from nrio.data.folder import write_sequence
from nrio.data.synthetic import make_sequence, round_robin
from nrio.localizer import load_model


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    root = tmp_path_factory.mktemp("one_tag_async")
    for i, name in enumerate(("a", "b", "c")):
        seq = make_sequence(T=120, tags=np.zeros((1, 3)), seed=i, name=name)
        raw = round_robin(seq, per_anchor_hz=10.0)
        noise = 0.02 * np.random.default_rng(i).standard_normal(raw.ranges.shape)
        raw = dataclasses.replace(raw, ranges=np.where(raw.mask, raw.ranges + noise, 0.0))
        late = raw.gt_t >= 1.0  # the ground truth starts 1 s after the ranges
        write_sequence(dataclasses.replace(raw, gt_t=raw.gt_t[late], gt=raw.gt[late]), root / name)
    return root


def _data(root) -> list[str]:
    return ["data=folder", f"data.root={root}", "data.train=[a]", "data.val=[b]", "data.test=[c]"]


def test_train_and_predict_on_one_tag_asynchronous_ranges(recording, tmp_path, caplog):
    overrides = [
        *_data(recording),
        "data.resample_hz=10",
        "data.resample_max_age_s=0.15",
        "model=ulsg",
        "debug=smoke",
        "baselines.uls_knn=null",
    ]
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    with caplog.at_level(logging.INFO):
        metrics = train.run(cfg, tmp_path / "run")
    for m in ("ulsg", "uls", "uls_calib", "ekf_cv"):
        assert np.isfinite(metrics[f"{m}/test/ape_xy_rmse"])
        assert f"{m}/test/ape_rot_deg_rmse" not in metrics  # one tag, no IMU: no rotation
        assert metrics[f"{m}/test/frames_outside_gt"] == 10  # the first second: not scored
    assert metrics["uls/test/valid_fraction"] > 0.95
    assert metrics["uls/test/ape_xy_rmse"] < 0.1
    assert "asynchronous" not in caplog.text  # the steps are assembled: no warning
    _, info = load_model(tmp_path / "run" / "checkpoints" / "last.ckpt")
    assert info["steps"] == {"resample_hz": 10.0, "resample_max_age_s": 0.15}
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        pcfg = compose(
            "predict",
            overrides=[
                f"ckpt={tmp_path / 'run' / 'checkpoints' / 'best.ckpt'}",
                f"data.root={recording}",
                "data.test=[c]",
            ],
        )
    with caplog.at_level(logging.INFO):
        pred = predict.run(pcfg, tmp_path / "pred")
    assert "the checkpoint's step assembly" in caplog.text
    assert pred["ulsg/test/ape_xy_rmse"] == pytest.approx(metrics["ulsg/test/ape_xy_rmse"])


def test_unassembled_asynchronous_ranges_warn_and_flag(recording, tmp_path, caplog):
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("eval", overrides=[*_data(recording), "method=uls"])
    from nrio.cli import eval as eval_cli

    with caplog.at_level(logging.WARNING):
        metrics = eval_cli.run(cfg, tmp_path)
    assert "data.resample_hz" in caplog.text  # the load report names the option
    assert metrics["uls/test/valid_fraction"] == 0.0 and metrics["uls/test/low_valid"] == 1
    assert "estimated only 0.0 %" in caplog.text
