"""Position-only least squares where the tags cannot fix the rotation (one tag, tags on a line),
and its rotation never scored."""

import numpy as np
import pytest

from nrio.baselines.knn import ULSKnn
from nrio.baselines.uls import ULS, ULSCalib
from nrio.data.synthetic import make_sequence
from nrio.evaluation.runner import evaluate_method
from nrio.lsq.uls import FrameSolver, rotation_observable, solve_sequence

ONE_TAG = np.zeros((1, 3))


@pytest.mark.parametrize(
    "tags, planar, expected",
    [
        (ONE_TAG, False, False),
        (ONE_TAG, True, False),
        ([[0, 0, 0], [0.3, 0, 0]], False, False),  # two tags: a line
        ([[0, 0, 0], [0.3, 0, 0]], True, True),  # ... which fixes a yaw
        ([[0, 0, 0], [0.3, 0, 0], [0.6, 0.01, 0]], False, False),  # within 3 cm of a line
        ([[0, 0, 0], [0.3, 0, 0], [0.1, 0.2, 0]], False, True),
        ([[0, 0, 0], [0, 0, 0.3]], True, False),  # one point seen from above
    ],
)
def test_rotation_observable(tags, planar, expected):
    assert rotation_observable(np.asarray(tags, float), planar) is expected


@pytest.mark.parametrize("planar", [False, True])
def test_one_tag_position_is_exact_and_valid(planar):
    seq = make_sequence(T=40, tags=ONE_TAG, planar=planar)
    res = solve_sequence(seq)
    assert res.rotation is False
    assert bool(res.valid.all())
    gt = seq.gt_at_steps()
    np.testing.assert_allclose(res.poses[:, :3].numpy(), gt[:, :3], atol=1e-6)
    # the rotation is a placeholder: identity
    np.testing.assert_allclose(res.poses[:, 3:].numpy(), np.tile([0, 0, 0, 1.0], (40, 1)))


def test_full_pose_still_solved_with_three_tags():
    res = solve_sequence(make_sequence(T=10))
    assert res.rotation is True and bool(res.valid.all())


@pytest.mark.parametrize("planar", [False, True])
@pytest.mark.parametrize("residual", ["squared", "range"])
def test_frame_solver_matches_batched_position_only(planar, residual):
    seq = make_sequence(T=15, tags=np.array([[0.1, 0.0, 0.05]]), noise=0.02, planar=planar)
    batched = solve_sequence(seq, residual=residual)
    solver = FrameSolver(
        seq.anchors_w,
        seq.tags_b,
        planar=planar,
        height=seq.meta.height,
        residual=residual,
        robust=None,
        robust_scale=0.1,
        max_dop=100.0,
    )
    assert solver.rotation is False and solver.setup.dof == (2 if planar else 3)
    init = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
    for k in range(len(seq)):
        pose, status, _, _ = solver.solve(seq.ranges[k], seq.mask[k], init)
        assert status == 0
        np.testing.assert_allclose(pose, batched.poses[k].numpy(), atol=1e-5)


@pytest.mark.parametrize("method", [ULS, ULSCalib, lambda: ULSKnn(k=10)])
def test_one_tag_baselines_valid_and_no_rotation_scored(method):
    train = [make_sequence(T=120, tags=ONE_TAG, noise=0.02, seed=s) for s in (1, 2)]
    test = make_sequence(T=60, tags=ONE_TAG, noise=0.02, seed=3)
    m = method().fit(train)
    traj = m.estimate(test)
    assert traj.valid.mean() > 0.95 and not traj.rot_valid.any()
    metrics, _ = evaluate_method(m, {"test": [test]})
    name = m.name
    assert metrics[f"{name}/test/valid_fraction"] > 0.95
    assert metrics[f"{name}/test/ape_xy_rmse"] < 0.05
    assert f"{name}/test/ape_rot_deg_rmse" not in metrics
    assert metrics[f"{name}/test/rot_fraction"] == 0.0
    assert f"{name}/test/low_valid" not in metrics
