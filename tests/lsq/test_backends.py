"""The compiled least-squares core (numba) takes the iterates of the same kernels run by the
interpreter (the ``interpreted_core`` fixture)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nrio.lsq import core
from nrio.lsq.core import operand
from nrio.lsq.uls import STATUS_DEGENERATE, STATUS_OK, STATUS_TOO_FEW, FrameSolver, operands

# 8 anchors x 3 tags, an indoor-like room; 9 anchors x 4 tags at about one height along a
# tunnel (nearly coplanar: the mirror image of a pose across their plane fits as well)
ROOM = np.array(
    [
        [0.0, 0.0, 0.3],
        [8.0, 0.0, 2.7],
        [8.0, 6.0, 0.4],
        [0.0, 6.0, 2.6],
        [4.0, -0.2, 2.9],
        [8.2, 3.0, 1.5],
        [4.0, 6.1, 0.2],
        [-0.1, 3.0, 2.2],
    ]
)
ROOM_TAGS = np.array([[0.25, 0.0, 0.1], [-0.15, 0.2, 0.0], [-0.1, -0.22, 0.05]])
TUNNEL = np.array([[5.0 * i, 2.5 * (-1) ** i, 3.0 + 0.04 * np.sin(1.7 * i)] for i in range(9)])
TUNNEL_TAGS = np.array([[0.3, 0.2, 0.0], [0.3, -0.2, 0.02], [-0.3, 0.2, 0.0], [-0.3, -0.2, -0.01]])
GEOMETRIES = {"room": (ROOM, ROOM_TAGS), "tunnel": (TUNNEL, TUNNEL_TAGS)}


def _frames(name: str, planar: bool, K: int, seed: int, drop: float = 0.15):
    """K random poses in the scene -> ground truth [K,7], noisy / biased ranges with a few
    outliers [K,M,A], masks [K,M,A] (some pairs dropped), perturbed initial poses [K,7]."""
    anchors, tags = GEOMETRIES[name]
    rng = np.random.default_rng(seed)
    if name == "room":
        pos = rng.uniform([1.0, 1.0, 0.8], [7.0, 5.0, 2.0], (K, 3))
    else:
        pos = rng.uniform([2.0, -1.5, 0.5], [38.0, 1.5, 1.5], (K, 3))
    yaw = rng.uniform(-np.pi, np.pi, K)
    if planar:
        pos[:, 2] = 1.0
        rot = Rotation.from_euler("z", yaw[:, None])
        d_rot = Rotation.from_euler("z", rng.normal(0, 0.2, (K, 1)))
    else:
        tilt = rng.normal(0, 0.15, (K, 2))
        rot = Rotation.from_euler("zyx", np.column_stack([yaw, tilt]))
        d_rot = Rotation.from_rotvec(rng.normal(0, 0.12, (K, 3)))
    gt = np.concatenate([pos, rot.as_quat()], 1)
    q = np.einsum("kij,mj->kmi", rot.as_matrix(), tags) + pos[:, None]
    ranges = np.linalg.norm(q[:, :, None] - anchors[None, None], axis=-1)
    ranges = ranges + 0.05 + 0.03 * rng.standard_normal(ranges.shape)
    outlier = rng.random(ranges.shape) < 0.03
    ranges[outlier] += rng.uniform(0.5, 2.0, outlier.sum())
    mask = rng.random(ranges.shape) > drop
    ranges[~mask] = np.nan  # never read where masked out
    init = gt.copy()
    init[:, :3] += rng.normal(0, 0.3, (K, 3)) * ([1, 1, 0] if planar else 1)
    init[:, 3:] = (d_rot * rot).as_quat()
    return gt, ranges, mask, init


def _pair(interpreted, anchors, tags, **kw):
    """Two solvers of one problem: the interpreted kernels' and the compiled ones'."""
    ref, fast = FrameSolver(anchors, tags, **kw), FrameSolver(anchors, tags, **kw)
    ref.kernels = interpreted
    return ref, fast


def _solvers(interpreted, name: str, planar: bool, **kw):
    anchors, tags = GEOMETRIES[name]
    kw = {"residual": "squared", "robust": None, "robust_scale": 0.1, "max_dop": 100.0, **kw}
    height = 1.0 if planar else None
    return _pair(interpreted, anchors, tags, planar=planar, height=height, **kw)


def _same_pose(a, b, atol=1e-8):
    np.testing.assert_allclose(a[:3], b[:3], rtol=0, atol=atol)
    assert abs(abs(float(a[3:] @ b[3:])) - 1.0) < atol  # q and -q are one rotation


def _state(solver, pose):
    """The kernels' state (x, R) of a pose [7]."""
    x, R = np.empty(3), np.empty((3, 3))
    solver.kernels.pose_to_state(solver.setup, operand(pose), x, R)
    return x, R


def _evaluate(solver, x, R, d, wm, squared, robust):
    """The kernels' cost at the state (x, R) and the normal matrix J^T W J."""
    P = solver.setup.dof
    H, g, C = np.empty((P, P)), np.empty(P), np.empty((P, P))
    cost = solver.kernels.evaluate(solver.setup, d, wm, squared, robust, False, x, R, H, g, C)
    return cost, H


def _cost(solver, pose, ranges, mask):
    """The solver's objective, sum over the valid pairs of rho(r), at ``pose``."""
    S = solver.setup
    return _evaluate(solver, *_state(solver, pose), *operands(ranges, mask), S.squared, S.robust)[0]


def _range_ssr(solver, pose, ranges, mask):
    """Sum over the valid pairs of the squared range residual ||q - a|| - d at ``pose``."""
    return _evaluate(solver, *_state(solver, pose), *operands(ranges, mask), False, 0)[0]


def _dop(solver, st, wm):
    """The solver's dilution of precision at the state ``st`` for the weights ``wm``."""
    d = np.zeros((len(solver.setup.tags), len(solver.setup.anchors)))
    H = _evaluate(solver, *st, d, wm, False, 0)[1]
    return solver.kernels._dop(solver.setup, H)


def _assert_same(ref, frame, res_np, res_nb, atol=1e-8):
    """The interpreted and compiled results of one frame agree: status, n, dop and pose to
    ``atol``.

    One exception, a tie at rounding level: where the optimum is flat to float64 (squared
    residuals of ~20 m ranges: d^2 ~ 400 m^2), the last Newton step changes the cost by about
    an ulp, and one path may accept it and the other not, leaving the poses that step apart
    (~1e-8 m). Such frames must then have equal costs to 1e-12."""
    (p_np, s_np, n_np, dop_np), (p_nb, s_nb, n_nb, dop_nb) = res_np, res_nb
    assert (s_np, n_np) == (s_nb, n_nb)
    if np.isfinite(dop_np) or np.isfinite(dop_nb):
        assert dop_nb == pytest.approx(dop_np, rel=1e-8, abs=1e-10)
    try:
        _same_pose(p_np, p_nb, atol)
        return 0
    except AssertionError:
        _same_pose(p_np, p_nb, 1e-6)
        c_np, c_nb = (_cost(ref, p, *frame) for p in (p_np, p_nb))
        assert c_nb == pytest.approx(c_np, rel=1e-12, abs=1e-14)
        return 1


@pytest.mark.parametrize("robust", [None, "huber", "cauchy"])
@pytest.mark.parametrize("residual", ["squared", "range"])
@pytest.mark.parametrize("planar", [True, False], ids=["planar", "6dof"])
@pytest.mark.parametrize("name", ["room", "tunnel"])
def test_numba_solve_matches_numpy(name, planar, residual, robust, interpreted_core):
    gt, ranges, mask, init = _frames(name, planar, K=25, seed=2 * len(name) + planar)
    ref, fast = _solvers(interpreted_core, name, planar, residual=residual, robust=robust)
    assert ref.kernels is not fast.kernels and fast.kernels is core
    statuses, ties = [], 0
    for k in range(len(gt)):
        frame = ranges[k], mask[k]
        res_np = ref.solve(*frame, init[k])
        ties += _assert_same(ref, frame, res_np, fast.solve(*frame, init[k]))
        statuses.append(res_np[1])
        for pose in (res_np[0], gt[k]):  # the range residual of the mirror test
            assert _range_ssr(fast, pose, *frame) == pytest.approx(
                _range_ssr(ref, pose, *frame), rel=1e-12, abs=1e-15
            )
    assert statuses.count(STATUS_OK) >= len(gt) // 2  # mostly well-posed frames
    assert ties <= 2


@pytest.mark.parametrize("planar", [True, False], ids=["planar", "6dof"])
@pytest.mark.parametrize(("residual", "robust"), [("squared", None), ("range", "huber")])
def test_every_iterate_matches(planar, residual, robust, interpreted_core):
    """The loop cut after 1, 2, ... iterations: the same state after each (same damping,
    acceptance and stopping decisions, not only the same optimum). A tie at rounding level
    (`_assert_same`) can only come once converged; the two paths then part by that last step."""
    gt, ranges, mask, init = _frames("room", planar, K=4, seed=7)
    init[:, :3] += 1.0  # a few more iterations
    for k in range(len(gt)):
        for iters in range(1, 13):
            ref, fast = _solvers(
                interpreted_core, "room", planar, residual=residual, robust=robust, max_iters=iters
            )
            frame = ranges[k], mask[k]
            res = ref.solve(*frame, init[k]), fast.solve(*frame, init[k])
            if _assert_same(ref, frame, *res):
                assert iters >= 4
                break


@pytest.mark.parametrize("planar", [True, False], ids=["planar", "6dof"])
def test_too_few_ranges(planar, interpreted_core):
    gt, ranges, mask, init = _frames("room", planar, K=1, seed=3, drop=0.0)
    dof = 3 if planar else 6
    few = np.zeros_like(mask[0])
    few.reshape(-1)[: dof - 1] = True
    for solver in _solvers(interpreted_core, "room", planar):
        pose, status, n, dop = solver.solve(ranges[0], few, init[0])
        assert (status, n, dop) == (STATUS_TOO_FEW, dof - 1, np.inf)
        _same_pose(pose, init[0], 1e-12)


@pytest.mark.parametrize("single_tag", [False, True], ids=["3tags", "1tag"])
@pytest.mark.parametrize("planar", [True, False], ids=["planar", "6dof"])
def test_collinear_anchors_are_degenerate_on_both(planar, single_tag, interpreted_core):
    """Anchors on one vertical line: the position around it is unobservable (from the lever
    arms of three tags barely: a huge dop; with one tag at the body origin not at all, nor
    the rotation: a singular matrix, dop inf)."""
    anchors = np.array([[2.0, 3.0, z] for z in (0.2, 1.0, 1.7, 2.5, 3.1, 3.6)])
    tags = np.zeros((1, 3)) if single_tag else ROOM_TAGS
    rng = np.random.default_rng(5)
    pos = np.array([4.0, 1.0, 1.0])
    quat = Rotation.from_euler("z", 0.4).as_quat()
    q = Rotation.from_quat(quat).apply(tags) + pos
    ranges = np.linalg.norm(q[:, None] - anchors[None], axis=-1)
    ranges += 0.01 * rng.standard_normal(ranges.shape)
    mask = np.ones(ranges.shape, dtype=bool)
    init = np.concatenate([pos + [0.2, -0.1, 0.0 if planar else 0.1], quat])
    kw = {"residual": "range", "robust": None, "robust_scale": 0.1, "max_dop": 100.0}
    height = 1.0 if planar else None
    ref, fast = _pair(interpreted_core, anchors, tags, planar=planar, height=height, **kw)
    res_np, res_nb = ref.solve(ranges, mask, init), fast.solve(ranges, mask, init)
    assert res_np[1] == res_nb[1] == STATUS_DEGENERATE
    if single_tag:
        assert res_np[3] == res_nb[3] == np.inf
        _same_pose(res_np[0], res_nb[0], 1e-8)
    else:  # ill-conditioned: dop (1e5 here) to rounding times its condition
        assert res_nb[3] == pytest.approx(res_np[3], rel=1e-2)
        assert res_np[3] > 1e4


@pytest.mark.parametrize("robust", [None, "cauchy"])
@pytest.mark.parametrize("planar", [True, False], ids=["planar", "6dof"])
def test_init_far_away(planar, robust, interpreted_core):
    gt, ranges, mask, init = _frames("room", planar, K=6, seed=11)
    init[:, :2] += [40.0, -25.0]
    init[:, 3:] = Rotation.from_quat(init[:, 3:]).inv().as_quat()
    ref, fast = _solvers(interpreted_core, "room", planar, robust=robust, residual="range")
    for k in range(len(gt)):
        frame = ranges[k], mask[k]
        _assert_same(ref, frame, ref.solve(*frame, init[k]), fast.solve(*frame, init[k]))


@pytest.mark.parametrize("planar", [True, False], ids=["planar", "6dof"])
def test_dop_matches_including_singular(planar, interpreted_core):
    gt, ranges, mask, init = _frames("tunnel", planar, K=5, seed=2)
    ref, fast = _solvers(interpreted_core, "tunnel", planar)
    for k in range(len(gt)):
        for wm in (
            mask[k].reshape(-1).astype(float),
            np.zeros(mask[k].size),  # nothing measured: singular
            np.eye(1, mask[k].size).ravel(),  # one range
        ):
            st = _state(ref, init[k])
            dop = _dop(fast, st, wm)
            expected = _dop(ref, st, wm)
            if np.isfinite(expected):
                assert dop == pytest.approx(expected, rel=1e-9)
            else:
                assert dop == np.inf


def test_float32_inputs_take_the_float64_path(interpreted_core):
    gt, ranges, mask, init = _frames("room", False, K=3, seed=4)
    ref, fast = _solvers(interpreted_core, "room", False)
    for k in range(len(gt)):
        r32, i32 = ranges[k].astype(np.float32), init[k].astype(np.float32)
        frame = r32, mask[k]
        _assert_same(ref, frame, ref.solve(*frame, i32), fast.solve(*frame, i32))


def test_import_without_a_writable_cache():
    """No cache locator (a read-only install without a user cache directory): the module
    warns and compiles without the cache instead of failing at import."""
    code = (
        "import warnings\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    from nrio.lsq import core\n"
        "assert any('compiling without a cache' in str(x.message) for x in w), w\n"
        "assert core._max(1.0, 2.0) == 2.0\n"
    )
    env = dict(os.environ, NUMBA_CACHE_LOCATOR_CLASSES="_IPythonCacheLocator")
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=300)


def test_numba_disable_jit_runs_the_kernels_uncompiled():
    """``NUMBA_DISABLE_JIT=1`` (numba's own switch, documented in `nrio.lsq.core`): the kernels
    are the plain functions, and a frame is solved by them."""
    code = textwrap.dedent(
        """
        import numpy as np
        from nrio.lsq import core
        from nrio.lsq.uls import FrameSolver
        assert not hasattr(core.solve_frame, "py_func")  # a plain function, not a dispatcher
        a = np.array([[0, 0, 0.5], [6, 0, 2.5], [6, 5, 0.3], [0, 5, 2.8]])
        t = np.array([[0.3, 0.0, 0.0], [-0.2, 0.2, 0.1]])
        s = FrameSolver(a, t, planar=True, height=1.0, residual="range")
        q = t + [2.0, 1.0, 1.0]  # at x, y = 2, 1, yaw 0
        d = np.linalg.norm(q[:, None] - a[None], axis=-1)
        pose, status, n, dop = s.solve(d, np.ones(d.shape, bool), np.r_[2.5, 1.5, 1, 0, 0, 0, 1])
        assert status == 0 and np.abs(pose[:2] - [2.0, 1.0]).max() < 1e-6, (pose, status)
        """
    )
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=300)
