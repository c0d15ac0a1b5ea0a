"""ULS: exact recovery, agreement with scipy, masking, flags and options."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from nrio.baselines.uls import ULS, ULSCalib
from nrio.data.synthetic import make_sequence
from nrio.geometry.poses import quat_to_yaw, tag_positions_w
from nrio.lsq.reference import solve_frame_scipy
from nrio.lsq.uls import (
    STATUS_DEGENERATE,
    STATUS_OK,
    STATUS_TOO_FEW,
    FrameSolver,
    solve_poses,
    solve_sequence,
)


def _solve(seq, **kw):
    return solve_sequence(seq, **kw)


def _rot_err_deg(q1, q2):
    return np.degrees((Rotation.from_quat(q1).inv() * Rotation.from_quat(q2)).magnitude())


@pytest.mark.parametrize("planar", [False, True])
@pytest.mark.parametrize("residual", ["squared", "range"])
def test_exact_ranges_recover_pose(planar, residual):
    seq = make_sequence(T=40, planar=planar)
    res = _solve(seq, residual=residual)
    assert (res.status == STATUS_OK).all()
    np.testing.assert_allclose(res.poses[:, :3].numpy(), seq.gt[:, :3], atol=1e-6)
    assert _rot_err_deg(res.poses[:, 3:].numpy(), seq.gt[:, 3:]).max() < 1e-4


@pytest.mark.parametrize("planar", [False, True])
@pytest.mark.parametrize(
    "residual,robust,scale",
    [
        ("squared", None, 0.1),
        ("range", None, 0.1),
        ("range", "huber", 0.05),
        ("squared", "cauchy", 0.5),
    ],
)
def test_matches_scipy_least_squares(planar, residual, robust, scale):
    seq = make_sequence(T=25, planar=planar, noise=0.05, seed=3)
    mask = seq.mask.copy()
    rng = np.random.default_rng(1)
    mask &= rng.random(mask.shape) > 0.2  # random missing measurements
    # a few gross outliers, where the robust losses matter
    ranges = seq.ranges + (rng.random(mask.shape) < 0.05) * 1.5
    seq = dataclasses.replace(seq, mask=mask, ranges=ranges)
    res = _solve(
        seq,
        residual=residual,
        robust=robust,
        robust_scale=scale,
        init=torch.from_numpy(seq.gt),
        tol=1e-14,
        step_tol=1e-10,
        max_iters=200,
    )
    agree = 0
    for k in range(len(seq)):
        gt = seq.gt[k]
        if planar:
            x0 = np.array([gt[0], gt[1], quat_to_yaw(gt[3:])])
        else:
            x0 = np.concatenate([gt[:3], Rotation.from_quat(gt[3:]).as_rotvec()])
        ref = solve_frame_scipy(
            seq.ranges[k],
            seq.mask[k],
            seq.anchors_w,
            seq.tags_b,
            x0,
            planar=planar,
            height=seq.meta.height,
            residual=residual,
            robust=robust,
            robust_scale=scale,
        )
        ours = res.poses[k].numpy()
        c_ours, c_ref = (_cost(seq, k, p, residual, robust, scale) for p in (ours, ref))
        # Where both reach the same minimum, the same pose. With outliers either solver may stop
        # in another local minimum; for the convex losses scipy's is then never the lower one.
        if robust != "cauchy":
            assert c_ours <= c_ref * (1 + 1e-7) + 1e-12
        if abs(c_ours - c_ref) <= 1e-6 * c_ref:
            np.testing.assert_allclose(ours[:3], ref[:3], atol=2e-4)
            assert _rot_err_deg(ours[None, 3:], ref[None, 3:])[0] < 0.05
            agree += 1
    assert agree >= 0.8 * len(seq)


def _cost(seq, k, pose, residual, robust, scale):
    q = tag_positions_w(pose[None], seq.tags_b)[0]
    d = np.linalg.norm(q[:, None] - seq.anchors_w[None], axis=-1)
    r = (d - seq.ranges[k] if residual == "range" else d**2 - seq.ranges[k] ** 2)[seq.mask[k]]
    if robust is None:
        return float((r**2).sum())
    a = np.abs(r) / scale
    rho = (
        np.where(a <= 1, r**2, scale**2 * (2 * a - 1))
        if robust == "huber"
        else scale**2 * np.log1p(a**2)
    )
    return float(rho.sum())


def test_linear_init_alone_converges_from_far():
    """No initial guess at all: the closed-form start must land in the right basin."""
    seq = make_sequence(T=30, planar=False, noise=0.02, seed=5)
    res = _solve(seq, residual="range")
    err = np.linalg.norm(res.poses[:, :3].numpy() - seq.gt[:, :3], axis=1)
    assert err.max() < 0.1


def test_too_few_ranges_are_flagged_and_finite():
    seq = make_sequence(T=10, planar=False)
    mask = seq.mask.copy()
    mask[2] = False  # no range at all
    mask[3, :, 2:] = False  # 6 ranges for 6 unknowns: solvable
    mask[4] = False
    mask[4, 0, :4] = True  # 4 ranges < 6 unknowns
    seq = dataclasses.replace(seq, mask=mask)
    res = _solve(seq)
    assert res.status[2] == STATUS_TOO_FEW and res.status[4] == STATUS_TOO_FEW
    assert res.num_ranges[3] == 6
    assert torch.isfinite(res.poses).all()
    assert (res.status[[0, 1, 5, 6]] == STATUS_OK).all()


def _frame_solver(seq, **kw):
    """The one-frame solver of the Localizer for a 6-DoF sequence (squared residual)."""
    kw = {"residual": "squared", "robust": None, "robust_scale": 0.1, "max_dop": 100.0, **kw}
    return FrameSolver(seq.anchors_w, seq.tags_b, planar=False, height=None, **kw)


def test_min_anchors_flags_frames_that_reach_few_anchors():
    seq = make_sequence(T=6, planar=False)
    A = seq.mask.shape[2]
    mask = seq.mask.copy()
    mask[2, :, 3:] = False  # every tag still ranges anchors 0-2: 3 anchors, enough ranges
    seq = dataclasses.replace(seq, mask=mask)
    assert _solve(seq).status[2] == STATUS_OK
    res = _solve(seq, min_anchors=4)
    assert res.status[2] == STATUS_TOO_FEW and (res.status[[0, 1, 3, 4, 5]] == STATUS_OK).all()
    assert (_solve(seq, min_anchors=A + 1).status == STATUS_TOO_FEW).all()
    # the one-frame solver of the Localizer flags the same frames
    solver = _frame_solver(seq, min_anchors=4)
    init = res.poses.numpy()
    for k in range(6):
        status = solver.solve(seq.ranges[k], mask[k], init[k])[1]
        assert status == res.status[k]


@pytest.mark.parametrize("bad", [-1, 2.5, "3", True])
def test_min_anchors_must_be_a_count(bad):
    seq = make_sequence(T=2, planar=False)
    with pytest.raises(ValueError, match="min_anchors"):
        _solve(seq, min_anchors=bad)
    with pytest.raises(ValueError, match="min_anchors"):
        _frame_solver(seq, min_anchors=bad)


def test_colinear_anchors_are_degenerate():
    anchors = np.array([[x, 0.0, 1.0] for x in (-3.0, -1.0, 1.0, 3.0)])
    seq = make_sequence(T=5, planar=False, anchors=anchors)
    res = _solve(seq, residual="range")
    assert (res.status == STATUS_DEGENERATE).all()
    assert torch.isfinite(res.poses).all()


def test_planar_two_anchors_far_from_each_other_is_solvable_but_dop_reported():
    anchors = np.array([[-4.0, 0.0, 1.0], [4.0, 0.5, 1.0]])
    seq = make_sequence(T=5, planar=True, anchors=anchors)
    res = _solve(seq, residual="range")
    assert torch.isfinite(res.dop).any() or (res.status == STATUS_DEGENERATE).all()
    assert torch.isfinite(res.poses).all()


def test_float32_matches_float64():
    seq = make_sequence(T=30, planar=True, noise=0.05)
    a = _solve(seq, residual="range").poses
    b = _solve(seq, residual="range", dtype=torch.float32).poses.double()
    assert (a[:, :2] - b[:, :2]).abs().max() < 1e-4


@pytest.mark.parametrize("kw", [{"residual": "cubic"}, {"robust": "tukey"}])
def test_unknown_options_raise(kw):
    with pytest.raises(ValueError, match="unknown"):
        _solve(make_sequence(T=3), **kw)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"max_dop": "big"}, "max_dop must be a number"),
        ({"max_iters": 2.5}, "max_iters must be an integer"),
        ({"tol": True}, "tol must be a number"),
        ({"side": 0}, "side must be"),
    ],
)
def test_bad_option_values_name_the_option(kw, match):
    with pytest.raises(ValueError, match=match):
        _solve(make_sequence(T=3), **kw)


def test_a_misspelt_option_is_refused_by_name():
    with pytest.raises(TypeError, match="max_iter"):
        _solve(make_sequence(T=3), max_iter=3)


def test_planar_needs_height():
    seq = make_sequence(T=3, planar=True)
    with pytest.raises(ValueError, match="height"):
        solve_poses(
            torch.from_numpy(seq.ranges),
            torch.from_numpy(seq.mask),
            torch.from_numpy(seq.anchors_w),
            torch.from_numpy(seq.tags_b),
            planar=True,
        )


def test_uls_method_holds_last_valid_pose():
    seq = make_sequence(T=10, planar=True)
    mask = seq.mask.copy()
    mask[4:6] = False
    seq = dataclasses.replace(seq, mask=mask)
    traj = ULS(residual="range").estimate(seq)
    assert not traj.valid[4] and not traj.valid[5] and traj.valid[6]
    np.testing.assert_array_equal(traj.poses[4], traj.poses[3])
    np.testing.assert_array_equal(traj.poses[5], traj.poses[3])


def test_uls_calib_removes_constant_pair_biases():
    rng = np.random.default_rng(0)
    train = make_sequence(T=200, planar=True, noise=0.01, seed=1)
    test = make_sequence(T=100, planar=True, noise=0.01, seed=2)
    bias = rng.uniform(0.05, 0.3, size=train.ranges.shape[1:])
    train = dataclasses.replace(train, ranges=train.ranges + bias)
    test = dataclasses.replace(test, ranges=test.ranges + bias)
    calib = ULSCalib(residual="range").fit([train])
    np.testing.assert_allclose(calib.bias.table(test), bias, atol=0.01)
    err_raw = np.linalg.norm(
        ULS(residual="range").estimate(test).poses[:, :2] - test.gt[:, :2], axis=1
    )
    err_cal = np.linalg.norm(calib.estimate(test).poses[:, :2] - test.gt[:, :2], axis=1)
    assert np.sqrt((err_cal**2).mean()) < 0.3 * np.sqrt((err_raw**2).mean())


def test_uls_calib_requires_fit_and_ground_truth():
    seq = make_sequence(T=5, planar=True)
    with pytest.raises(RuntimeError, match="fit"):
        ULSCalib().estimate(seq)
    no_gt = dataclasses.replace(seq, gt=None, gt_t=None)
    with pytest.raises(ValueError, match="ground truth"):
        ULSCalib().fit([no_gt])


@pytest.mark.parametrize("planar", [False, True])
def test_compiled_batch_equals_the_interpreted_one(planar, monkeypatch, interpreted_core):
    seq = make_sequence(T=30, planar=planar, noise=0.05, seed=7)
    mask = seq.mask & (np.random.default_rng(0).random(seq.mask.shape) > 0.3)
    seq = dataclasses.replace(seq, mask=mask)
    a = _solve(seq, residual="squared")
    monkeypatch.setattr("nrio.lsq.uls.core", interpreted_core)  # what FrameSolver runs
    b = _solve(seq, residual="squared")
    np.testing.assert_allclose(a.poses.numpy(), b.poses.numpy(), atol=1e-6)
    np.testing.assert_allclose(a.cost.numpy(), b.cost.numpy(), rtol=1e-6, atol=1e-9)
    assert torch.equal(a.status, b.status)


def test_ranges_no_pose_explains_are_flagged_inconsistent():
    from nrio.lsq.uls import STATUS_INCONSISTENT

    seq = make_sequence(T=6, planar=False)
    ranges = seq.ranges.copy()
    ranges[2, :, :3] += 6.0  # half the anchors 6 m too far: no pose fits these ranges
    seq = dataclasses.replace(seq, ranges=ranges)
    res = _solve(seq, residual="range")
    assert res.status[2] == STATUS_INCONSISTENT and (res.status[[0, 1, 3]] == STATUS_OK).all()
    solver = _frame_solver(seq, residual="range")
    assert solver.solve(seq.ranges[2], seq.mask[2], seq.gt[2])[1] == STATUS_INCONSISTENT
    assert solver.solve(seq.ranges[1], seq.mask[1], seq.gt[1])[1] == STATUS_OK


@pytest.mark.parametrize("planar", [False, True])
@pytest.mark.parametrize("compiled", [True, False], ids=["numba", "interpreted"])
def test_newton_terms_complete_the_hessian_of_the_squared_cost(planar, compiled, interpreted_core):
    """J^T W J + the Newton terms equal half the finite-difference Hessian of the squared cost
    in the solver's own (right-perturbation) coordinates, away from the solution where the
    residuals are large; the compiled and interpreted kernels add the same terms."""
    seq = make_sequence(T=3, planar=planar, noise=0.3, seed=2)
    kw = {"residual": "squared", "robust": None, "robust_scale": 0.1, "max_dop": 100.0}
    solvers = [
        FrameSolver(seq.anchors_w, seq.tags_b, planar=planar, height=seq.meta.height, **kw)
        for _ in range(2)
    ]
    solvers[1].kernels = interpreted_core
    if not compiled:
        solvers[0].kernels = interpreted_core
    gt = seq.gt
    for k in range(len(gt)):
        start = gt[k].copy()
        start[:3] += [0.3, -0.2, 0.0 if planar else 0.4]
        if planar:
            yaw = 2 * np.arctan2(gt[k, 5], gt[k, 6]) + 0.2
            start[3:] = [0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)]
        else:
            turn = Rotation.from_rotvec([0.2, -0.1, 0.3])
            start[3:] = (Rotation.from_quat(gt[k, 3:]) * turn).as_quat()
        Cs = []
        for solver in solvers:
            S, kern = solver.setup, solver.kernels
            d = np.where(seq.mask[k], seq.ranges[k], 0.0)
            wm = seq.mask[k].reshape(-1).astype(float)
            x, R = np.empty(3), np.empty((3, 3))
            kern.pose_to_state(S, start, x, R)
            P = solver.setup.dof
            H, g, C = np.empty((P, P)), np.empty(P), np.empty((P, P))
            kern.evaluate(S, d, wm, True, 0, True, x, R, H, g, C)
            h = 1e-4
            E = np.eye(P) * h

            def f(dx, S=S, kern=kern, d=d, wm=wm, x=x, R=R):
                xc, Rc = np.empty(3), np.empty((3, 3))
                kern.step(S, x, R, dx, xc, Rc)
                return kern.frame_cost(S, d, wm, xc, Rc)

            fd = np.zeros((P, P))
            for i in range(P):
                for j in range(P):
                    fd[i, j] = (
                        f(E[i] + E[j]) - f(E[i] - E[j]) - f(-E[i] + E[j]) + f(-E[i] - E[j])
                    ) / (4 * h * h)
            scale = np.abs(fd).max()
            assert (np.abs(0.5 * fd - (H + C)) / scale).max() < 1e-4
            assert (np.abs(0.5 * fd - H) / scale).max() > 1e-2  # the terms matter here
            Cs.append((C, scale))
        np.testing.assert_allclose(Cs[0][0], Cs[1][0], rtol=1e-8, atol=1e-8 * Cs[0][1])


@pytest.mark.parametrize("planar", [False, True])
def test_linear_start_is_exact_on_exact_ranges(planar):
    seq = make_sequence(T=20, planar=planar)
    res = _solve(seq, max_iters=0)
    np.testing.assert_allclose(res.poses[:, :3].numpy(), seq.gt[:, :3], atol=1e-6)
    assert _rot_err_deg(res.poses[:, 3:].numpy(), seq.gt[:, 3:]).max() < 1e-4


def test_linear_start_with_fewer_than_three_tags_located_puts_the_body_on_them():
    """6-DoF, one tag located per frame (the others range too few anchors): no rotation, the
    body at the tag less its lever arm (off by at most twice the lever arm), each frame from
    its own ranges alone."""
    seq = make_sequence(T=20, planar=False)
    mask = seq.mask.copy()
    mask[:, 1:, 3:] = False  # tags 1, 2: 3 anchors each, too few to be located
    seq = dataclasses.replace(seq, mask=mask)
    res = _solve(seq, max_iters=0)
    lever = np.linalg.norm(seq.tags_b[0])
    err = np.linalg.norm(res.poses[:, :3].numpy() - seq.gt[:, :3], axis=1)
    assert err.max() <= 2 * lever + 1e-6
    np.testing.assert_allclose(res.poses[:, 3:].numpy(), np.tile([0, 0, 0, 1.0], (20, 1)))
