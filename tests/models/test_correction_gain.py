"""``correction_gain="learned"``: the Kalman-like gain that applies the graph's translation.

What it must do: the gain is P / (P + S) per axis of N, P (the prior's variance) is carried
and grows by the process noise over each step, shrinks by (1 - K) on an update and not at all
on a step without ranges; an untrained model still returns its prior; gradients reach the
new parameters; a variant without an IMU refuses it, and so does an unknown value.
"""

from __future__ import annotations

import functools

import pytest
import torch

from nrio.models.fusion import IMU_INPUTS, STATIC_INPUTS, STEP_INPUTS, RangingOdometry
from nrio.models.inertial import InertialNet
from nrio.models.uwb_gat import UWBGraphNet
from nrio.sim.generate import Simulator, load_scene_config
from nrio.training.prepare import prepare_sequence


@pytest.fixture(scope="module")
def prep():
    cfg = load_scene_config("outdoor", {"splits": {"test": {"count": 1, "duration": 4.0}}})
    seq = Simulator(cfg, seed=1).sequence("test", 0).sequence
    return {k: v.double() if v.is_floating_point() else v for k, v in prepare_sequence(seq).items()}


def _model(**kw):
    torch.manual_seed(0)
    net = functools.partial(UWBGraphNet, hidden=16, heads=2, layers=2)
    ir = functools.partial(InertialNet, feat_dim=4, channels=8, hidden=16)
    kw.setdefault("correction_gain", "learned")
    return RangingOdometry(net, name="ir_ulsg", inertial=ir, use_ls=True, **kw).double()


def _step_input(prep, k):
    x = {key: prep[key][k : k + 1] for key in STEP_INPUTS + IMU_INPUTS}
    x.update({key: prep[key][None] for key in STATIC_INPUTS})
    return x


def _set_head(model, translation, log_var):
    """The graph's last layer outputs constants: a translation in N and the log-variances."""
    last = model.measurement.net.head[-1]
    torch.nn.init.zeros_(last.weight)
    with torch.no_grad():
        last.bias.zero_()
        last.bias[:3] = torch.as_tensor(translation) / model.measurement.length_scale
        last.bias[6:9] = log_var


def _start(model, prep, k, sigma):
    return model.initial_state(
        prep["gt_p_w"][k : k + 1],
        prep["gt_R_w"][k : k + 1],
        prep["gt_v_w"][k : k + 1],
        pos_sigma=torch.tensor([sigma], dtype=torch.float64),
    )


def test_the_gain_is_the_variance_ratio_and_the_variance_is_carried(prep):
    model = _model()
    _set_head(model, [0.3, -0.2, 0.1], log_var=0.0)  # S = residual_scale^2 = 0.01 m^2
    state = _start(model, prep, 5, sigma=0.2)
    q = torch.nn.functional.softplus(model.process_noise_raw)
    dt = prep["step_dt"][6]
    P = 0.04 + q * dt  # the prior's variance after the step's growth
    new, out = model.step(state, _step_input(prep, 6))
    K = P / (P + 0.01)
    torch.testing.assert_close(out["gain"][0], K)
    torch.testing.assert_close(new["P"][0], (1 - K) * P)
    # the applied correction, in N, is K times the graph's: against the same step with a zero
    # translation (which returns the prior, the previous pose (+) the IMU's delta)
    _set_head(model, [0.0, 0.0, 0.0], log_var=0.0)
    _, prior = model.step(state, _step_input(prep, 6))
    applied = out["p_n"][0] - prior["p_n"][0]
    torch.testing.assert_close(applied, K * torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64))


def test_a_large_graph_variance_keeps_the_prior_and_a_small_one_takes_the_correction(prep):
    model = _model()
    shift = torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64)
    state = _start(model, prep, 5, sigma=0.5)
    _set_head(model, [0.0, 0.0, 0.0], log_var=0.0)
    _, prior = model.step(state, _step_input(prep, 6))
    _set_head(model, shift, log_var=10.0)  # S = 0.01 e^10 = 220 m^2: K ~ 1e-3
    _, ignored = model.step(state, _step_input(prep, 6))
    assert (ignored["p_n"] - prior["p_n"]).norm() < 2e-3
    _set_head(model, shift, log_var=-10.0)  # S ~ 5e-7 m^2: K ~ 1
    _, taken = model.step(state, _step_input(prep, 6))
    torch.testing.assert_close(taken["p_n"] - prior["p_n"], shift[None], atol=1e-4, rtol=0)


def test_a_step_without_ranges_keeps_its_prior_and_grows_the_variance(prep):
    model = _model()
    _set_head(model, [0.3, 0.3, 0.3], log_var=0.0)
    state = _start(model, prep, 5, sigma=0.1)
    x = _step_input(prep, 6)
    x["mask"] = torch.zeros_like(x["mask"])
    new, out = model.step(state, x)
    q = torch.nn.functional.softplus(model.process_noise_raw)
    torch.testing.assert_close(new["P"][0], 0.01 + q * prep["step_dt"][6])
    torch.testing.assert_close(out["gain"], torch.zeros_like(out["gain"]))


def test_an_untrained_model_returns_its_prior_and_online_starts_from_start_pos_sigma(prep):
    model = _model(start_pos_sigma=2.0)
    state = model.initial_state(prep["gt_p_w"][:2], prep["gt_R_w"][:2])
    torch.testing.assert_close(state["P"], torch.full((2, 3), 4.0, dtype=torch.float64))
    plain = _model(correction_gain="full")
    s_plain = plain.initial_state(prep["gt_p_w"][:1], prep["gt_R_w"][:1])
    s_gain = model.initial_state(prep["gt_p_w"][:1], prep["gt_R_w"][:1])
    # the same inertial net (same seed) and a zero head: both give the IMU prior
    plain.inertial.load_state_dict(model.inertial.state_dict())
    _, a = plain.step(s_plain, _step_input(prep, 1))
    _, b = model.step(s_gain, _step_input(prep, 1))
    torch.testing.assert_close(a["p_w"], b["p_w"])


def test_gradients_reach_the_process_noise_and_the_variance_head(prep):
    model = _model()
    torch.nn.init.normal_(model.measurement.net.head[-1].weight, std=0.1)
    torch.nn.init.normal_(model.measurement.net.head[-1].bias, std=0.1)
    state = _start(model, prep, 0, sigma=0.5)
    loss = 0.0
    for k in range(1, 8):
        state, out = model.step(state, _step_input(prep, k))
        loss = loss + ((out["p_w"] - prep["gt_p_w"][k]) ** 2).sum()
    loss.backward()
    assert model.process_noise_raw.grad is not None
    assert model.process_noise_raw.grad.abs().sum() > 0
    assert model.measurement.net.head[-1].weight.grad[6:9].abs().sum() > 0


def test_bad_settings_are_clear_errors():
    net = functools.partial(UWBGraphNet, hidden=16, heads=2, layers=2)
    with pytest.raises(ValueError, match="needs an IMU variant"):
        RangingOdometry(net, name="ulsg", use_ls=True, correction_gain="learned")
    with pytest.raises(ValueError, match="correction_gain must be one of"):
        _model(correction_gain="kalman")
    with pytest.raises(ValueError, match="start_pos_sigma"):
        _model(start_pos_sigma=0.0)
