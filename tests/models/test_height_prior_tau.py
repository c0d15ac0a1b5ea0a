"""``height_prior_tau``: each step pulls the height toward the train flights' mean.

What it must do: the step's height is the one without the pull moved by step_dt / tau of the
way to the prior's mean, x and y untouched; the velocity sees the pull as part of the step's
correction; it needs the prior set, an IMU variant and a tau >= 0; nrio-train's fitting path
(`uses_height_prior`) covers it."""

from __future__ import annotations

import functools

import pytest
import torch

from nrio.models.fusion import RangingOdometry
from nrio.models.uwb_gat import UWBGraphNet
from tests.models.test_correction_gain import _model, _start, _step_input, prep  # noqa: F401


def _pair(tau):
    plain = _model(correction_gain="full")
    pulled = _model(correction_gain="full", height_prior_tau=tau)
    pulled.load_state_dict(plain.state_dict(), strict=False)  # the same weights
    pulled.set_start_height(2.0, 0.5)
    return plain, pulled


def test_the_height_moves_step_dt_over_tau_of_the_way_to_the_mean(prep):  # noqa: F811
    plain, pulled = _pair(tau=4.0)
    assert pulled.uses_height_prior and not plain.uses_height_prior
    state = _start(plain, prep, 5, sigma=0.1)
    x = _step_input(prep, 6)
    new0, out0 = plain.step(state, x)
    new1, out1 = pulled.step(state, x)
    g = prep["step_dt"][6] / 4.0
    z0 = out0["p_w"][0, 2]
    torch.testing.assert_close(out1["p_w"][0, 2], z0 + g * (2.0 - z0))
    torch.testing.assert_close(out1["p_w"][0, :2], out0["p_w"][0, :2])
    # the pull is part of the correction the velocity state sees
    assert not torch.allclose(new1["v"][0, 2], new0["v"][0, 2])
    torch.testing.assert_close(new1["v"][0, :2], new0["v"][0, :2])


def test_it_needs_a_prior_an_imu_and_a_valid_tau(prep):  # noqa: F811
    model = _model(correction_gain="full", height_prior_tau=4.0)
    with pytest.raises(ValueError, match="no height prior was set"):
        _start(model, prep, 5, sigma=0.1)
    with pytest.raises(ValueError, match="height_prior_tau must be >= 0"):
        _model(correction_gain="full", height_prior_tau=-1.0)
    net = functools.partial(UWBGraphNet, hidden=16, heads=2, layers=2)
    with pytest.raises(ValueError, match="needs an IMU variant"):
        RangingOdometry(net, name="ug", height_prior_tau=4.0)
    with pytest.raises(ValueError, match="set_start_height needs"):
        _model(correction_gain="full").set_start_height(2.0, 0.5)


def test_with_a_band_the_pull_acts_only_beyond_it(prep):  # noqa: F811
    plain = _model(correction_gain="full")
    state = _start(plain, prep, 5, sigma=0.1)
    x = _step_input(prep, 6)
    z0 = plain.step(state, x)[1]["p_w"][0, 2].detach()
    g = prep["step_dt"][6] / 4.0
    for mean in (float(z0) + 0.3, float(z0) - 3.0, float(z0) + 3.0):
        banded = _model(correction_gain="full", height_prior_tau=4.0, height_prior_band=2.0)
        banded.load_state_dict(plain.state_dict(), strict=False)
        banded.set_start_height(mean, 0.5)  # the band: mean ± 1.0 m
        z1 = banded.step(state, x)[1]["p_w"][0, 2]
        off = mean - z0
        beyond = torch.sign(off) * (off.abs() - 1.0).clamp_min(0.0)
        torch.testing.assert_close(z1, z0 + g * beyond)
        assert (z1 == z0) == (abs(float(off)) <= 1.0)  # inside the band: untouched


def test_a_band_needs_a_tau_and_is_not_negative():
    with pytest.raises(ValueError, match="needs height_prior_tau > 0"):
        _model(correction_gain="full", height_prior_band=2.0)
    with pytest.raises(ValueError, match="height_prior_band must be >= 0"):
        _model(correction_gain="full", height_prior_tau=4.0, height_prior_band=-1.0)
