"""``model.frame=world``: the paper's Sec. IV-D ablation, the graph working in W instead of N."""

from __future__ import annotations

import functools

import roma
import torch

from nrio.models.fusion import RangingOdometry
from nrio.models.uwb_gat import UWBGraphNet
from tests.models.test_graphs_and_ug import _inputs


def _pair():
    net = functools.partial(UWBGraphNet, hidden=16, heads=2, layers=2)
    torch.manual_seed(0)
    nominal = RangingOdometry(net, name="ulsg", use_ls=True, prior_residual=True)
    torch.nn.init.normal_(nominal.measurement.net.head[-1].weight, std=0.1)
    world = RangingOdometry(net, name="ulsg", use_ls=True, prior_residual=True, frame="world")
    world.load_state_dict(nominal.state_dict())
    return nominal, world


def test_the_world_frame_is_the_nominal_model_with_n_equal_to_w():
    nominal, world = _pair()
    x = _inputs(B=3, M=2, A=5, seed=1)
    g = torch.Generator().manual_seed(2)
    x["n_center"] = torch.randn(3, 3, generator=g) * 4  # a nominal frame far from W
    x["n_rot"] = roma.random_rotmat(3)
    p0, R0 = torch.randn(3, 3, generator=g), roma.random_rotmat(3)
    _, out_w = world.step(world.initial_state(p0, R0, n_rot=x["n_rot"]), x)
    at_w = dict(x, n_center=torch.zeros(3, 3), n_rot=torch.eye(3).expand(3, 3, 3))
    _, ref = nominal.step(nominal.initial_state(p0, R0), at_w)
    for key in ("p_w", "R_w"):
        torch.testing.assert_close(out_w[key], ref[key])
    torch.testing.assert_close(out_w["p_n"], out_w["p_w"])  # N is W
    # the nominal model does see the frame: its estimate differs
    _, out_n = nominal.step(nominal.initial_state(p0, R0), x)
    assert (out_n["p_w"] - out_w["p_w"]).abs().max() > 1e-4


def test_frames_of_a_batch():
    nominal, world = _pair()
    c, R = torch.randn(2, 5, 3), roma.random_rotmat((2, 5))
    assert all(a is b for a, b in zip(nominal.frames(c, R), (c, R), strict=True))
    c_w, R_w = world.frames(c, R)
    assert torch.equal(c_w, torch.zeros_like(c)) and torch.equal(R_w, torch.eye(3).expand_as(R))
