"""``start_height_prior``: a run's start height fused with the train flights' heights.

What it must do: the start z is the inverse-variance mean of the start's own z and the prior,
x and y are kept, and with the learned gain P starts at the fused variance, expressed per axis
of the first step's nominal frame; it needs a prior and refuses a bad one; nrio-train fits it
on the train flights, the checkpoint carries it, and a planar train split is a clear error.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch

from nrio.data.sequence import Meta, Sequence
from nrio.models.fusion import RangingOdometry
from nrio.models.inertial import InertialNet
from nrio.models.uwb_gat import UWBGraphNet
from nrio.training.prepare import height_prior


def _model(**kw):
    torch.manual_seed(0)
    net = functools.partial(UWBGraphNet, hidden=16, heads=2, layers=2)
    ir = functools.partial(InertialNet, feat_dim=4, channels=8, hidden=16)
    return RangingOdometry(
        net, name="ir_ulsg", inertial=ir, use_ls=True, start_height_prior=True, **kw
    ).double()


def _start(model, z, sigma, n_rot=None):
    p = torch.tensor([[1.0, -2.0, z]], dtype=torch.float64)
    R = torch.eye(3, dtype=torch.float64)[None]
    s = torch.tensor([sigma], dtype=torch.float64)
    return model.initial_state(p, R, pos_sigma=s, n_rot=n_rot)


def test_the_start_height_is_the_inverse_variance_mean_and_xy_are_kept():
    model = _model()
    model.set_start_height(2.0, 0.5)
    state = _start(model, z=5.0, sigma=1.0)
    w_start, w_prior = 1.0, 4.0  # 1 / 1^2, 1 / 0.5^2
    expected = (5.0 * w_start + 2.0 * w_prior) / (w_start + w_prior)
    torch.testing.assert_close(
        state["p"][0], torch.tensor([1.0, -2.0, expected], dtype=torch.float64)
    )
    # a start whose own z is sure keeps it; a vague one takes the prior's
    assert float(_start(model, z=5.0, sigma=1e-3)["p"][0, 2]) == pytest.approx(5.0, abs=1e-4)
    assert float(_start(model, z=5.0, sigma=1e3)["p"][0, 2]) == pytest.approx(2.0, abs=1e-4)


def test_with_the_learned_gain_the_variance_starts_fused_per_axis_of_n():
    model = _model(correction_gain="learned")
    model.set_start_height(2.0, 0.5)
    fused = 1.0 / (1.0 + 4.0)
    state = _start(model, z=5.0, sigma=1.0)  # N's axes are W's
    torch.testing.assert_close(state["P"][0], torch.tensor([1.0, 1.0, fused], dtype=torch.float64))
    # N's first axis along W's z, its third along W's x: the variances follow the axes
    n_rot = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]], dtype=torch.float64)
    state = _start(model, z=5.0, sigma=1.0, n_rot=n_rot)
    torch.testing.assert_close(state["P"][0], torch.tensor([fused, 1.0, 1.0], dtype=torch.float64))
    # a frame turned 45 degrees about W's x: N's axes 2 and 3 share W's y and z variances
    c = math.sqrt(0.5)
    n_rot = torch.tensor([[[1.0, 0.0, 0.0], [0.0, c, -c], [0.0, c, c]]], dtype=torch.float64)
    state = _start(model, z=5.0, sigma=1.0, n_rot=n_rot)
    half = 0.5 * (1.0 + fused)
    torch.testing.assert_close(state["P"][0], torch.tensor([1.0, half, half], dtype=torch.float64))


def test_without_a_prior_set_or_with_a_bad_one_it_fails_clearly():
    model = _model()
    with pytest.raises(ValueError, match="no height prior was set"):
        _start(model, z=5.0, sigma=1.0)
    with pytest.raises(ValueError, match="std"):
        model.set_start_height(2.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        model.set_start_height(float("nan"), 0.5)
    plain = RangingOdometry(functools.partial(UWBGraphNet, hidden=16, heads=2, layers=2))
    with pytest.raises(ValueError, match="start_height_prior=true"):
        plain.set_start_height(2.0, 0.5)
    assert "start_height" not in plain.state_dict()  # old checkpoints load as before


def test_the_prior_travels_in_the_state_dict():
    model = _model()
    model.set_start_height(1.7, 0.3)
    other = _model()
    other.load_state_dict(model.state_dict())
    torch.testing.assert_close(other.start_height, torch.tensor([1.7, 0.3], dtype=torch.float64))


def _flight(name, z, planar=False):
    t = np.arange(5) * 0.1
    gt = np.zeros((5, 8))
    gt[:, 0] = t
    gt[:, 3] = z
    gt[:, 7] = 1.0
    return Sequence(
        name=name,
        anchor_ids=["a0", "a1", "a2"],
        anchors_w=np.eye(3),
        tag_ids=["t0"],
        tags_b=np.zeros((1, 3)),
        t=t,
        ranges=np.ones((5, 1, 3)),
        mask=np.ones((5, 1, 3), bool),
        gt_t=gt[:, 0],
        gt=gt[:, 1:],
        meta=Meta(planar=planar, height=1.0 if planar else None),
    )


def test_height_prior_is_the_train_heights_mean_and_std_and_refuses_planar_flights():
    mean, std = height_prior([_flight("a", 1.0), _flight("b", 3.0)])
    assert (mean, std) == pytest.approx((2.0, 1.0))
    with pytest.raises(ValueError, match="'p' is planar"):
        height_prior([_flight("a", 1.0), _flight("p", 1.0, planar=True)])
    with pytest.raises(ValueError, match="needs train sequences"):
        height_prior([])


def test_nrio_train_refuses_the_prior_on_planar_train_flights(tmp_path):
    from hydra import compose, initialize_config_dir

    from nrio.cli import train
    from nrio.config import config_dir
    from nrio.config_schema import ConfigError
    from nrio.data.folder import write_sequence
    from nrio.data.synthetic import make_sequence

    for i, name in enumerate(("a", "b")):
        write_sequence(make_sequence(T=40, planar=True, seed=i, name=name), tmp_path / name)
    overrides = [
        "data=folder",
        f"data.root={tmp_path}",
        "data.train=[a]",
        "data.val=[b]",
        "data.test=[b]",
        "model=ug",
        "model.start_height_prior=true",
        "debug=smoke",
        "baselines={}",
    ]
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    with pytest.raises(ConfigError, match="model.start_height_prior.*'a' is planar"):
        train.run(cfg, tmp_path / "run")
