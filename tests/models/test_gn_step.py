"""``prior_gn_step``: the body node's Gauss-Newton step of the prior by the step's ranges.

What it must do: from a prior off the truth by a few centimetres, with the simulator's ranges
corrected for their pair biases and a weak prior, one step lands near the truth (the
linearisation error is second order), its variance shrinks below the prior's; with a strong
prior it barely moves; without ranges it is zero and the variance is the prior's; a model with
it takes 6 more body inputs and trains (gradients reach the graph)."""

from __future__ import annotations

import functools

import pytest
import torch

from nrio.geometry.nominal import points_w_to_n, rotations_w_to_n
from nrio.models.fusion import RangingOdometry
from nrio.models.measurement import range_residuals
from nrio.models.uwb_gat import UWBGraphNet
from nrio.sim.generate import Simulator, load_scene_config
from nrio.training.prepare import prepare_sequence
from tests.models.test_correction_gain import _model, _start, _step_input


@pytest.fixture(scope="module")
def exact():
    """An outdoor flight inside the hull with noise-free, unbiased ranges from true anchors."""
    cfg = load_scene_config(
        "outdoor",
        {
            "splits": {"test": {"count": 1, "duration": 4.0}},
            "geometry": {"anchor_survey_sigma": 0.0},
            "uwb": {
                "sigma": 1e-6,
                "sigma_per_m": 0.0,
                "pair_bias_std": 0.0,
                "pair_bias_mean": 0.0,
                "multipath": {"p_los": 0.0, "p_nlos": 0.0},
            },
        },
    )
    seq = Simulator(cfg, seed=1).sequence("test", 0).sequence
    return {k: v.double() if v.is_floating_point() else v for k, v in prepare_sequence(seq).items()}


def _gn(model, prep, k, offset, sigma):
    x = _step_input(prep, k)
    x["ranges"] = torch.where(x["mask"], x["ranges"], torch.zeros_like(x["ranges"]))
    c, Rn = x["n_center"], x["n_rot"]
    p_w = prep["gt_p_w"][k : k + 1] + torch.as_tensor(offset, dtype=torch.float64)
    p_n = points_w_to_n(p_w, c, Rn)
    R_n = rotations_w_to_n(prep["gt_R_w"][k : k + 1], Rn)
    anchors_n = points_w_to_n(x["anchors_w"], c[:, None], Rn[:, None])
    var = torch.full_like(p_n, sigma**2)
    step, post = model.measurement._gn_step(x, *range_residuals(x, p_n, R_n, anchors_n)[1:], var)
    truth_n = points_w_to_n(prep["gt_p_w"][k : k + 1], c, Rn)
    return step, post, truth_n - p_n, var, x


def test_one_step_from_a_near_prior_lands_on_the_truth(exact):
    model = _model(prior_gn_step=True)
    k = exact["gt_p_w"].shape[0] - 1  # the flight's end: the 4 s flight is still outside
    for offset in ([0.05, -0.03, 0.04], [-0.1, 0.08, 0.0]):
        step, post, want, var, _ = _gn(model, exact, k, offset, sigma=10.0)
        assert (step - want).norm() < 0.2 * want.norm()
        assert (post < var).all()
    strong, _, want, _, _ = _gn(model, exact, k, [0.05, -0.03, 0.04], sigma=1e-3)
    assert strong.norm() < 0.01 * want.norm()


def test_without_ranges_the_step_is_zero_and_the_variance_the_prior(exact):
    model = _model(prior_gn_step=True)
    _, _, _, var, x = _gn(model, exact, 5, [0.05, 0.0, 0.0], sigma=0.5)
    x = dict(x, mask=torch.zeros_like(x["mask"]))
    p_n = torch.zeros(1, 3, dtype=torch.float64)
    R_n = torch.eye(3, dtype=torch.float64)[None]
    step, post = model.measurement._gn_step(
        x, *range_residuals(x, p_n, R_n, x["anchors_w"])[1:], var
    )
    assert (step == 0).all()
    torch.testing.assert_close(post, var)


def test_a_model_with_it_has_six_more_body_inputs_and_trains(exact):
    base, gn = _model(), _model(prior_gn_step=True)

    def body_inputs(m):
        return m.measurement.net.encoders["body"][0].in_features

    assert body_inputs(gn) == body_inputs(base) + 6
    state = _start(gn, exact, 0, 0.5)
    loss = 0.0
    for k in range(3):
        state, out = gn.step(state, _step_input(exact, k))
        loss = loss + (out["p_w"] - exact["gt_p_w"][k : k + 1]).square().sum()
    loss.backward()
    grads = [p.grad for p in gn.measurement.net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_bad_values_are_refused():
    net = functools.partial(UWBGraphNet, hidden=8, heads=1, layers=1)
    with pytest.raises(ValueError, match="gn_range_sigma"):
        RangingOdometry(net, prior_gn_step=True, gn_range_sigma=0.0)
