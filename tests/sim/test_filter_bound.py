"""The causal (filter) position bound: closed forms it must meet and its input checks."""

import numpy as np
import pytest

from nrio.geometry.crlb import filter_position_bound
from tests.sim.test_sim_crlb import ANCHORS, POSE, TAGS

QUIET = dict(accel_noise_density=1e-9, accel_bias_init=0.0, prior_vel_std=1e-9)


def _static(T):
    return np.repeat(POSE[None], T, axis=0), 0.1 * np.arange(T)


def _range_jacobian(pose):
    """d range / d position by finite differences (independent of crlb.py)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_quat(pose[3:]).apply(TAGS)

    def ranges(p):
        return np.linalg.norm((q + p)[:, None] - ANCHORS[None], axis=-1).ravel()

    h = 1e-6
    return np.stack(
        [(ranges(pose[:3] + h * e) - ranges(pose[:3] - h * e)) / (2 * h) for e in np.eye(3)], 1
    )


def test_static_body_meets_the_batch_information():
    """A body at rest with a known, still velocity: the bound after T steps is the batch one."""
    T, sigma, prior = 40, 0.1, np.array([2.0, 3.0, 0.5])
    pose, t = _static(T)
    bound = filter_position_bound(ANCHORS, TAGS, pose, t, sigma, prior_pos_std=prior, **QUIET)
    H = _range_jacobian(POSE)
    for k in (0, 9, T - 1):
        info = np.diag(1 / prior**2) + (k + 1) * H.T @ H / sigma**2
        expected = np.sqrt(np.diag(np.linalg.inv(info)))
        np.testing.assert_allclose(bound[k].numpy(), expected, rtol=1e-4)


def test_masked_ranges_carry_no_information():
    T = 10
    pose, t = _static(T)
    mask = np.ones((T, len(TAGS), len(ANCHORS)), bool)
    mask[5:] = False  # nothing after step 5: the bound holds (the body is still)
    b = filter_position_bound(ANCHORS, TAGS, pose, t, 0.1, mask, **QUIET).numpy()
    np.testing.assert_allclose(b[5:], b[4:5].repeat(T - 5, 0), rtol=1e-6)
    assert (b[1:5] < b[:4]).all()


def test_unknown_pair_biases_leave_a_floor():
    """With a constant unknown bias per pair, averaging more frames of a still body stops
    helping; with the biases known the bound keeps falling as 1 / sqrt(T)."""
    T = 400
    pose, t = _static(T)
    known = filter_position_bound(ANCHORS, TAGS, pose, t, 0.1, **QUIET).numpy()
    unknown = filter_position_bound(
        ANCHORS, TAGS, pose, t, 0.1, pair_bias_std=0.05, **QUIET
    ).numpy()
    assert (unknown >= known - 1e-12).all()
    norm = lambda b: np.linalg.norm(b, axis=-1)  # noqa: E731
    assert norm(known)[39] / norm(known)[-1] == pytest.approx(np.sqrt(10), rel=1e-3)
    assert norm(unknown)[39] / norm(unknown)[-1] < 1.2
    assert norm(unknown)[-1] > 5 * norm(known)[-1]


def test_accelerometer_noise_lets_the_bound_grow_without_ranges():
    T = 50
    pose, t = _static(T)
    mask = np.zeros((T, len(TAGS), len(ANCHORS)), bool)
    mask[0] = True
    b = filter_position_bound(
        ANCHORS, TAGS, pose, t, 0.1, mask, accel_noise_density=0.05, prior_vel_std=0.1
    ).numpy()
    assert (np.diff(np.linalg.norm(b, axis=-1)) > 0).all()


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(t=np.arange(3) * 0.1), "t has 3 steps"),
        (dict(t=np.array([0.0, 0.1, 0.1, 0.2])), "strictly increasing"),
        (dict(accel_noise_density=0.0), "accel_noise_density"),
    ],
)
def test_bad_inputs_are_named(change, match):
    pose, t = _static(4)
    kw = dict(t=t, accel_noise_density=1e-3) | change
    with pytest.raises(ValueError, match=match):
        filter_position_bound(ANCHORS, TAGS, pose, sigma=0.1, **kw)
