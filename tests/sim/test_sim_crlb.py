"""The CRLB, and the check that ties simulator and solver: ULS attains it on Gaussian LOS data."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from nrio.geometry.crlb import position_crlb
from nrio.geometry.poses import tag_positions_w
from nrio.lsq.uls import solve_poses
from nrio.sim.generate import load_scene_config
from nrio.sim.uwb import UwbParams, simulate_ranges

# A 3-D installation with height spread (so that z is observable) and a 4-tag drone.
ANCHORS = np.array(
    [
        [-5, -4, 0.5],
        [5, -4, 3.0],
        [5, 4, 0.5],
        [-5, 4, 3.0],
        [0, -5, 2.5],
        [0, 5, 1.0],
        [-6, 0, 2.0],
        [6, 0, 0.8],
    ],
    float,
)
TAGS = np.array(load_scene_config("tunnel")["tags"], float)
POSE = np.concatenate([[0.7, -0.4, 1.6], Rotation.from_euler("zyx", [40, 5, -3], True).as_quat()])
INDOOR = load_scene_config("indoor")
GAUSSIAN_LOS = UwbParams(
    sigma=0.1,
    sigma_per_m=0.0,
    pair_bias_mean=0.0,
    pair_bias_std=0.0,
    multipath_p_los=0.0,
    packet_loss=0.0,
)


def numeric_fisher_bound(anchors, tags, pose, sigma, planar=False):
    """The bound from a finite-difference Jacobian of the ranges (independent of crlb.py)."""

    def ranges(x):
        if planar:
            p = np.array([x[0], x[1], pose[2]])
            rot = Rotation.from_euler("z", x[2])
        else:
            p = x[:3]
            rot = Rotation.from_quat(pose[3:]) * Rotation.from_rotvec(x[3:])
        q = rot.apply(tags) + p
        return np.linalg.norm(q[:, None] - anchors[None], axis=-1).ravel()

    if planar:
        x0 = np.array([pose[0], pose[1], Rotation.from_quat(pose[3:]).as_euler("ZYX")[0]])
    else:
        x0 = np.concatenate([pose[:3], np.zeros(3)])
    h = 1e-6
    J = np.stack(
        [(ranges(x0 + h * e) - ranges(x0 - h * e)) / (2 * h) for e in np.eye(len(x0))], axis=1
    )
    cov = np.linalg.inv(J.T @ J / sigma**2)
    n = 2 if planar else 3
    return np.sqrt(np.trace(cov[:n, :n]))


def test_bound_matches_a_finite_difference_fisher_matrix():
    np.testing.assert_allclose(
        float(position_crlb(ANCHORS, TAGS, POSE, 0.1)),
        numeric_fisher_bound(ANCHORS, TAGS, POSE, 0.1),
        rtol=1e-6,
    )
    a, t = np.array(INDOOR["geometry"]["anchors"]), np.array(INDOOR["tags"])
    pose = np.concatenate([[0.5, -0.3, 0.964], Rotation.from_euler("z", 1.2).as_quat()])
    np.testing.assert_allclose(
        float(position_crlb(a, t, pose, 0.05, planar=True)),
        numeric_fisher_bound(a, t, pose, 0.05, planar=True),
        rtol=1e-6,
    )


def test_bound_is_the_solvers_dilution_of_precision_at_the_truth():
    poses = np.stack([POSE, POSE + [1.0, 0.5, -0.3, 0, 0, 0, 0]])
    q = tag_positions_w(poses, TAGS)
    d = np.linalg.norm(q[:, :, None] - ANCHORS[None, None], axis=-1)
    res = solve_poses(
        torch.from_numpy(d),
        torch.ones(d.shape, dtype=torch.bool),
        torch.from_numpy(ANCHORS),
        torch.from_numpy(TAGS),
        residual="range",
    )
    np.testing.assert_allclose(
        res.dop.numpy(), position_crlb(ANCHORS, TAGS, poses, 1.0).numpy(), rtol=1e-6
    )


def test_bound_scales_masks_and_flags_unobservable_frames():
    b1 = position_crlb(ANCHORS, TAGS, POSE, 0.1)
    assert float(position_crlb(ANCHORS, TAGS, POSE, 0.2)) == pytest.approx(2 * float(b1))
    mask = np.ones((2, 4, 8), bool)
    mask[1, :, 4:] = False  # half the anchors lost
    mask3 = np.zeros((1, 4, 8), bool)
    mask3[0, :, 0] = True  # one anchor: position unobservable
    b = position_crlb(ANCHORS, TAGS, np.stack([POSE, POSE]), 0.1, mask)
    assert float(b[0]) == pytest.approx(float(b1)) and float(b[1]) > float(b1)
    assert torch.isinf(position_crlb(ANCHORS, TAGS, POSE[None], 0.1, mask3)).all()
    # Per-range sigma: a noisier anchor weighs less.
    sigma = np.full((1, 4, 8), 0.1)
    sigma[..., 0] = 1.0
    assert float(position_crlb(ANCHORS, TAGS, POSE[None], sigma)[0]) > float(b1)


def monte_carlo(anchors, tags, pose, planar, n=1000, seed=0):
    """ULS (range residual) RMSE over ``n`` noise draws of the simulator's Gaussian channel."""
    tags_w = tag_positions_w(np.repeat(pose[None], n, axis=0), tags)
    rs = simulate_ranges(
        tags_w,
        anchors,
        GAUSSIAN_LOS,
        np.zeros((len(tags), len(anchors))),
        np.random.default_rng(seed),
    )
    assert rs.mask.all() and not rs.multipath.any()
    res = solve_poses(
        torch.from_numpy(rs.ranges),
        torch.from_numpy(rs.mask),
        torch.from_numpy(anchors),
        torch.from_numpy(tags),
        residual="range",
        planar=planar,
        height=pose[2] if planar else None,
    )
    assert bool(res.valid.all())
    k = 2 if planar else 3
    err = res.poses[:, :k].numpy() - pose[:k]
    return np.sqrt(np.mean(np.sum(err**2, axis=1)))


def test_uls_monte_carlo_rmse_attains_the_bound_6dof():
    rmse = monte_carlo(ANCHORS, TAGS, POSE, planar=False)
    bound = float(position_crlb(ANCHORS, TAGS, POSE, GAUSSIAN_LOS.sigma))
    assert abs(rmse / bound - 1) < 0.10, (rmse, bound)


def test_uls_monte_carlo_rmse_attains_the_bound_planar_indoor():
    a, t = np.array(INDOOR["geometry"]["anchors"]), np.array(INDOOR["tags"])
    pose = np.concatenate([[0.5, -0.3, 0.964], Rotation.from_euler("z", 1.2).as_quat()])
    rmse = monte_carlo(a, t, pose, planar=True)
    bound = float(position_crlb(a, t, pose, GAUSSIAN_LOS.sigma, planar=True))
    assert abs(rmse / bound - 1) < 0.10, (rmse, bound)
