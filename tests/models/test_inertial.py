"""IR (the IMU network) and the IR-UG / IR-ULSG fusion: physics of the untrained prior, masking
of variable sample counts, gradients through a window, clear errors without an IMU."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import roma
import torch

from nrio.data.synthetic import make_sequence
from nrio.geometry.rotations import yaw_of, yaw_rotmat
from nrio.models.fusion import RangingOdometry
from nrio.models.inertial import InertialNet
from nrio.models.uwb_gat import UWBGraphNet
from nrio.sim.generate import Simulator, load_scene_config
from nrio.training.online import run_online
from nrio.training.prepare import imu_per_step, prepare_sequence


@pytest.fixture(scope="module")
def flight():
    """A 10 s simulated outdoor flight (4 tags, 4 anchors, 200 Hz IMU, 20 Hz UWB)."""
    cfg = load_scene_config("outdoor", {"splits": {"test": {"count": 1, "duration": 10.0}}})
    seq = Simulator(cfg, seed=0).sequence("test", 0).sequence
    return seq, {
        k: v.double() if v.is_floating_point() else v for k, v in prepare_sequence(seq).items()
    }


def _ir_model(use_ls=True, feat_dim=8):
    torch.manual_seed(0)
    net = functools.partial(UWBGraphNet, hidden=16, heads=2, layers=2)
    ir = functools.partial(InertialNet, feat_dim=feat_dim, channels=8, hidden=16)
    return RangingOdometry(net, name="ir_ulsg" if use_ls else "ir_ug", inertial=ir, use_ls=use_ls)


def test_imu_samples_are_binned_between_steps():
    t = np.array([0.1, 0.2, 0.3, 0.35])
    imu_t = np.arange(40) / 100
    out = imu_per_step(t, imu_t, np.arange(len(imu_t))[:, None] * np.ones((1, 6)))
    counts = out["imu_mask"].sum(1).tolist()
    assert counts == [10, 10, 10, 5]  # (t[k-1], t[k]]; step 0 keeps one step before it
    assert out["imu"].shape == (4, 10, 6)
    torch.testing.assert_close(out["imu_dt"].sum(1), torch.tensor([0.1, 0.1, 0.1, 0.05]).double())
    assert out["imu"][1, 0, 0] == 11  # the first sample after t[0] = 0.1 (index 10 is at 0.1)


def test_an_imu_gap_is_not_integrated_as_one_long_sample():
    t = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    imu_t = np.concatenate([np.arange(0.0, 0.2, 0.01), np.arange(0.45, 0.5001, 0.01)])
    out = imu_per_step(t, imu_t, np.zeros((len(imu_t), 6)), max_gap=0.02)
    assert out["imu_mask"][2:4].sum() == 0  # steps inside the gap have no sample
    assert out["imu_dt"].max() <= 0.02 + 1e-12


def test_untrained_ir_is_a_strapdown_integrator(flight):
    """With the true previous pose and velocity, the untrained IR's delta is the true motion:
    checks gravity's sign, the rotation to W and the binning against the simulator."""
    seq, prep = flight
    net = InertialNet().double()
    with torch.no_grad():
        out = net(
            prep["imu"][1:],
            prep["imu_dt"][1:],
            prep["imu_mask"][1:],
            prep["gt_R_w"][:-1],
            prep["gt_v_w"][:-1],
            prep["step_dt"][1:],
            net.initial_state(len(seq.t) - 1, prep["gt_p_w"]),
        )
    true_delta = prep["gt_p_w"][1:] - prep["gt_p_w"][:-1]
    err = (out["delta_p"] - true_delta).norm(dim=-1)
    assert true_delta.norm(dim=-1).mean() > 0.02  # it moves ~5 cm per step ...
    assert err.max() < 1e-3  # ... and the IMU delta is right to < 1 mm
    rot_err = roma.rotmat_geodesic_distance(
        out["delta_R"] @ prep["gt_R_w"][:-1], prep["gt_R_w"][1:]
    )
    assert rot_err.max() < np.radians(0.1)
    v_next = prep["gt_v_w"][:-1] + out["accel"] * prep["step_dt"][1:, None]
    assert (v_next - prep["gt_v_w"][1:]).norm(dim=-1).max() < 0.02


def test_padding_samples_changes_nothing(flight):
    _, prep = flight
    net = InertialNet(channels=8, hidden=16, feat_dim=4).double()
    torch.nn.init.normal_(net.delta_head[-1].weight, std=0.1)
    k = slice(5, 9)
    args = [prep["imu"][k], prep["imu_dt"][k], prep["imu_mask"][k]]
    padded = [torch.nn.functional.pad(args[0], (0, 0, 0, 7))] + [
        torch.nn.functional.pad(a, (0, 7)) for a in args[1:]
    ]
    padded[0][:, -7:] = 1e3  # junk behind the mask
    rest = [prep["gt_R_w"][k], prep["gt_v_w"][k], prep["step_dt"][k]]
    h = net.initial_state(4, prep["gt_p_w"])
    a, b = net(*args, *rest, h), net(*padded, *rest, h)
    for key in ("delta_p", "feat", "h"):
        torch.testing.assert_close(a[key], b[key])


@pytest.mark.parametrize("use_ls", [False, True])
def test_ir_rollout_gradients_reach_both_networks(flight, use_ls):
    _, prep = flight
    model = _ir_model(use_ls).double()
    torch.nn.init.normal_(model.measurement.net.head[-1].weight, std=0.1)
    torch.nn.init.normal_(model.inertial.delta_head[-1].weight, std=0.1)
    B, K = 2, 6
    batch = {k: torch.stack([prep[k][s : s + K] for s in (0, 40)]) for k in model.step_inputs}
    batch.update(
        {
            k: prep[k].expand(B, *prep[k].shape)
            for k in ("anchors_w", "tags_b", "tag_valid", "planar", "height")
        }
    )
    batch["mask"][:, 3] = False  # a step without ranges: the IMU alone carries it
    state = model.initial_state(
        prep["gt_p_w"][[0, 40]], prep["gt_R_w"][[0, 40]], prep["gt_v_w"][[0, 40]]
    )
    out = model.rollout(batch, state, tbptt=3)
    assert out["delta_w"].shape == (B, K, 3)
    loss = (out["p_n"] ** 2).sum() + (out["delta_w"] ** 2).sum()
    loss.backward()
    for part in (model.measurement.net, model.inertial):
        grads = [p.grad for p in part.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads)
        assert any(g.abs().sum() > 0 for g in grads)
    assert model.velocity_gain_logit.grad is not None


def test_ir_online_pass_is_finite_and_causal(flight):
    seq, prep = flight
    model = _ir_model(True)
    prep = {k: v.float() if v.is_floating_point() else v for k, v in prep.items()}
    poses, valid = run_online(model, prep)
    assert poses.shape == (len(seq.t), 7) and np.isfinite(poses).all()
    cut = {k: v[:50] if v.ndim and len(v) == len(seq.t) else v for k, v in prep.items()}
    head, _ = run_online(model, cut)  # the first 50 estimates do not see the future
    np.testing.assert_allclose(head, poses[:50], atol=1e-5)


def test_ir_variant_without_imu_is_a_clear_error():
    seq = make_sequence(T=30, planar=False, seed=0, name="no_imu_here")
    with pytest.raises(ValueError, match="needs IMU"):
        run_online(_ir_model(), prepare_sequence(seq))


def test_carried_velocity_and_bias_stay_bounded(flight):
    """A wildly wrong graph correction cannot grow the IR state without bound."""
    _, prep = flight
    model = _ir_model(True, feat_dim=4).double()
    torch.nn.init.normal_(model.measurement.net.head[-1].weight, std=50.0)  # absurd corrections
    state = model.initial_state(prep["gt_p_w"][:1], prep["gt_R_w"][:1])
    static = {k: prep[k][None] for k in ("anchors_w", "tags_b", "tag_valid", "planar", "height")}
    for k in range(40):
        x = dict(static, **{key: prep[key][k][None] for key in model.step_inputs})
        state, _ = model.step(state, x)
    assert state["v"].norm() <= model.max_speed + 1e-9
    assert state["b"].abs().max() <= model.max_accel_bias + 1e-12


def test_rotation_correction_is_checked():
    with pytest.raises(ValueError, match="rotation_correction must be one of"):
        _ir_model().rotation_correction = "none"


def _frame_at_truth(prep, k, yaw_err_deg, model):
    """Step k's inputs with exact ranges at the true pose, and that pose turned by a yaw."""
    x = {key: prep[key][k : k + 1] for key in model.step_inputs}
    x.update(
        {key: prep[key][None] for key in ("anchors_w", "tags_b", "tag_valid", "planar", "height")}
    )
    p, R = prep["gt_p_w"][k : k + 1], prep["gt_R_w"][k : k + 1]
    tags_w = (R[:, None] @ x["tags_b"][..., None])[..., 0] + p[:, None]
    exact = (tags_w[:, :, None] - x["anchors_w"][:, None]).norm(dim=-1)
    x["ranges"], x["mask"] = exact, torch.ones_like(x["mask"])
    turn = yaw_rotmat(torch.tensor([math.radians(yaw_err_deg)], dtype=R.dtype))
    return x, p, turn @ R


@pytest.mark.parametrize("err", [-8.0, -2.0, 3.0, 10.0])
def test_ranging_yaw_step_turns_back_to_the_true_heading(flight, err):
    """At gain 1 the step is one Gauss-Newton step in yaw: from a few degrees off with exact
    ranges it lands within a tenth of the error of the truth (the opposite sign, near size)."""
    _, prep = flight
    model = _ir_model(True).double()
    model.heading_gain, model.max_heading_step = 1.0, 1.0
    x, p, R = _frame_at_truth(prep, 20, err, model)
    step = math.degrees(model._ranging_yaw_step(x, p, R).item())
    assert abs(step + err) < 0.1 * abs(err), (err, step)
    model.heading_gain = 0.05
    assert math.degrees(model._ranging_yaw_step(x, p, R).item()) == pytest.approx(0.05 * step)


def test_ranging_yaw_step_is_bounded_robust_and_zero_without_ranges(flight):
    _, prep = flight
    model = _ir_model(True).double()
    model.heading_gain, model.max_heading_step = 1.0, 1.0
    x, p, R = _frame_at_truth(prep, 20, 6.0, model)
    clean = model._ranging_yaw_step(x, p, R).item()
    nlos = dict(x, ranges=x["ranges"].clone())
    nlos["ranges"][0, 0, 0] += 3.0  # one NLOS range, 3 m long
    robust = model._ranging_yaw_step(nlos, p, R).item()
    model.heading_huber = 1e3  # no down-weighting: plain least squares
    plain = model._ranging_yaw_step(nlos, p, R).item()
    assert abs(robust - clean) < 0.5 * abs(plain - clean)
    none = dict(x, mask=torch.zeros_like(x["mask"]))
    assert model._ranging_yaw_step(none, p, R).item() == 0.0
    model.max_heading_step = 0.01
    assert model._ranging_yaw_step(x, p, R).abs().item() == pytest.approx(0.01)


def test_ranging_heading_recovers_a_wrong_start_online(flight):
    """``rotation_correction="ranging"`` on the (noisy, simulated) flight from a 30 deg wrong
    start: the yaw error after 5 s is a fraction of the start's, while with ``graph`` (the
    untrained graph's rotation output is zero) the gyro keeps it."""
    _, prep = flight
    model = _ir_model(True).double()  # untrained: the graph's last layer is small
    errors = {}
    for mode in ("graph", "ranging"):
        model.rotation_correction = mode
        model.heading_gain = 0.1
        R0 = (
            yaw_rotmat(torch.tensor([math.radians(30.0)], dtype=torch.float64)) @ prep["gt_R_w"][:1]
        )
        state = model.initial_state(prep["gt_p_w"][:1], R0, prep["gt_v_w"][:1])
        static = {
            k: prep[k][None] for k in ("anchors_w", "tags_b", "tag_valid", "planar", "height")
        }
        for k in range(100):
            x = dict(static, **{key: prep[key][k : k + 1] for key in model.step_inputs})
            state, _ = model.step(state, x)
        dyaw = yaw_of(state["R"] @ prep["gt_R_w"][99:100].transpose(-1, -2))
        errors[mode] = abs(math.degrees(dyaw.item()))
    assert errors["graph"] > 25.0
    assert errors["ranging"] < 10.0, errors


def test_ranging_options_are_checked():
    net = functools.partial(UWBGraphNet, hidden=16, heads=2, layers=2)
    with pytest.raises(ValueError, match="needs an IMU variant"):
        RangingOdometry(net, name="ug", rotation_correction="ranging")
    ir = functools.partial(InertialNet, feat_dim=4, channels=8, hidden=16)
    with pytest.raises(ValueError, match="heading_gain must be in"):
        RangingOdometry(net, name="ir_ug", inertial=ir, heading_gain=0.0)
