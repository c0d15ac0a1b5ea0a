"""The checkpoints shipped with the package: ``ckpt=pretrained:<name>`` and
``Localizer.from_pretrained``, loaded as data."""

from __future__ import annotations

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from nrio.cli import predict
from nrio.config import config_dir
from nrio.data.splits import load_splits
from nrio.localizer import Localizer, checkpoint_path, load_model, pretrained_names


def test_the_indoor_models_are_shipped_small_and_load_as_data():
    assert pretrained_names() == ["indoor_ug", "indoor_ulsg"]
    for name in pretrained_names():
        path = checkpoint_path(f"pretrained:{name}")
        assert path.stat().st_size < 2_000_000  # weights and config, no optimizer state
        model, info = load_model(f"pretrained:{name}")
        assert model.name == name.removeprefix("indoor_") and not model.uses_imu
        assert info["prior_uls"]["residual"] == "squared"


def test_an_unknown_pretrained_name_lists_the_shipped_ones():
    with pytest.raises(ValueError, match=r"no pretrained checkpoint 'outdoor_ug'.*indoor_ug"):
        load_model("pretrained:outdoor_ug")


def test_nrio_predict_runs_the_pretrained_ug_on_the_indoor_test_track(tmp_path):
    """The README's figure for it: test xy <= 0.030 m."""
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("predict", overrides=["ckpt=pretrained:indoor_ug", "data=indoor"])
    metrics = predict.run(cfg, tmp_path)
    assert metrics["ug/test/ape_xy_rmse"] <= 0.030
    assert metrics["ug/test/valid_fraction"] > 0.99


def test_the_localizer_from_pretrained_streams_the_indoor_track():
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("predict", overrides=["ckpt=pretrained:indoor_ulsg", "data=indoor"])
    (seq,) = load_splits(cfg.data, ("test",))["test"]
    loc = Localizer.from_pretrained(
        "indoor_ulsg",
        seq.anchors_w,
        seq.tags_b,
        planar=seq.meta.planar,
        height=seq.meta.height,
    )
    gt = seq.gt_at_steps()
    n = 400
    poses = [loc.step(seq.t[k], np.where(seq.mask[k], seq.ranges[k], np.nan)) for k in range(n)]
    assert loc.valid
    err = np.linalg.norm(np.array(poses)[100:, :2] - gt[100:n, :2], axis=1)
    assert np.sqrt((err**2).mean()) < 0.1


def test_strip_checkpoint_keeps_the_weights_and_config_alone(tmp_path):
    """How the shipped checkpoints are made from a training run's: the optimizer and callback
    states go, the model loads as before."""
    import torch

    from nrio.training.checkpoint_io import load_checkpoint, strip_checkpoint

    shipped = load_checkpoint(checkpoint_path("pretrained:indoor_ug"))
    full = dict(shipped, optimizer_states=[{"state": {0: torch.zeros(10_000)}}], epoch=9)
    full["callbacks"] = {"ModelCheckpoint": {"best_model_score": torch.tensor(0.03)}}
    torch.save(full, tmp_path / "best.ckpt")
    out = strip_checkpoint(tmp_path / "best.ckpt", tmp_path / "shipped" / "indoor_ug.ckpt")
    assert set(load_checkpoint(out)) == {"state_dict", "nrio"}
    assert out.stat().st_size < (tmp_path / "best.ckpt").stat().st_size
    model, info = load_model(out)
    reference, _ = load_model("pretrained:indoor_ug")
    assert info == shipped["nrio"]
    for key, value in reference.state_dict().items():
        assert torch.equal(model.state_dict()[key], value), key
