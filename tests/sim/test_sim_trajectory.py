import numpy as np
import pytest

from nrio.sim.trajectory import GRAVITY, random_goals_in_box, steer_walk, thrust_attitude


@pytest.mark.parametrize("kind", ["flight", "trolley"])
def test_speed_and_acceleration_limits_hold_between_knots(motions, kind):
    make, limits = motions[kind]
    m = make()
    t = np.linspace(0, m.duration, 20001)
    assert np.linalg.norm(m.velocity(t), axis=1).max() <= limits.max_speed * (1 + 1e-9)
    assert np.linalg.norm(m.acceleration(t), axis=1).max() <= limits.max_accel * (1 + 1e-9)
    # The motion is not trivially slow: the limits are approached.
    assert np.linalg.norm(m.acceleration(t), axis=1).max() > 0.5 * limits.max_accel


@pytest.mark.parametrize("kind", ["flight", "trolley"])
def test_derivatives_are_exact(motions, kind):
    m = motions[kind][0]()
    t = np.linspace(2.0, m.duration - 1.0, 400)
    h = 1e-4
    fd_v = (m.position(t + h) - m.position(t - h)) / (2 * h)
    fd_a = (m.velocity(t + h) - m.velocity(t - h)) / (2 * h)
    np.testing.assert_allclose(m.velocity(t), fd_v, atol=1e-6)
    np.testing.assert_allclose(m.acceleration(t), fd_a, atol=1e-6)
    # Body angular rate: R^T dR/dt.
    fd_w = (m.rotation(t - h).inv() * m.rotation(t + h)).as_rotvec() / (2 * h)
    np.testing.assert_allclose(m.angular_rate_b(t), fd_w, atol=1e-5)


def test_starts_at_rest_and_poses_are_unit_quaternions(motions):
    m = motions["flight"][0]()
    t = np.linspace(0, 1.0, 11)
    np.testing.assert_allclose(m.velocity(t), 0, atol=1e-12)
    np.testing.assert_allclose(m.angular_rate_b(t), 0, atol=1e-6)  # spline ringing only
    poses = m.poses(np.linspace(0, m.duration, 100))
    np.testing.assert_allclose(np.linalg.norm(poses[:, 3:], axis=1), 1, atol=1e-12)
    with pytest.raises(ValueError, match="outside"):
        m.position([m.duration + 1.0])


def test_multirotor_thrust_axis_follows_specific_force(motions):
    make, limits = motions["flight"]
    m = make()
    t = np.linspace(0, m.duration, 3001)
    f_w = m.acceleration(t) + [0, 0, GRAVITY]
    z_b = m.rotation(t).apply([0, 0, 1])
    cos = np.einsum("ni,ni->n", z_b, f_w) / np.linalg.norm(f_w, axis=1)
    # Exact at the attitude knots, within a fraction of a degree between them.
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.2
    tilt = np.degrees(np.arccos(np.clip(z_b[:, 2], -1, 1)))
    assert tilt.max() < np.degrees(np.arctan(limits.max_accel / GRAVITY)) + 0.2


def test_thrust_attitude_is_level_with_the_given_yaw_at_hover():
    rot = thrust_attitude(np.zeros((3, 3)), np.array([0.0, 1.0, -2.0]))
    np.testing.assert_allclose(rot.as_euler("ZYX")[:, 0], [0.0, 1.0, -2.0], atol=1e-12)
    np.testing.assert_allclose(rot.as_euler("ZYX")[:, 1:], 0, atol=1e-12)


def test_trolley_is_planar_stays_in_its_box_and_faces_where_it_goes(motions):
    make, limits = motions["trolley"]
    m = make()
    t = np.linspace(0, m.duration, 8001)
    p = m.position(t)
    np.testing.assert_allclose(p[:, 2], 0.964, atol=1e-12)
    assert np.abs(p[:, :2]).max() < 1.6
    rv = m.rotation(t).as_rotvec()
    np.testing.assert_allclose(rv[:, :2], 0, atol=1e-12)
    w = m.angular_rate_b(t)
    np.testing.assert_allclose(w[:, :2], 0, atol=1e-12)
    assert np.abs(w[:, 2]).max() <= limits.max_yaw_rate * 1.01
    v = m.velocity(t)
    moving = np.linalg.norm(v[:, :2], axis=1) > 0.2
    heading = np.arctan2(v[moving, 1], v[moving, 0])
    yaw = m.rotation(t[moving]).as_euler("ZYX")[:, 0]
    err = np.degrees(np.abs((yaw - heading + np.pi) % (2 * np.pi) - np.pi))
    assert np.median(err) < 10.0


def test_same_seed_same_motion_other_seed_other_motion(motions):
    flight = motions["flight"][0]
    t = np.linspace(0, 30, 301)
    np.testing.assert_array_equal(flight(3).poses(t), flight(3).poses(t))
    assert np.abs(flight(3).position(t) - flight(4).position(t)).max() > 1.0


def test_steer_walk_bounds_its_steps():
    rng = np.random.default_rng(1)
    goals = random_goals_in_box([-5, -5], [5, 5], (1.0, 3.0), rng)
    P = steer_walk(np.zeros(2), goals, 500, 0.5, max_speed=2.0, max_accel=1.0, reach=0.5, rest=4)
    V = np.diff(P, axis=0) / 0.5
    assert np.linalg.norm(V, axis=1).max() <= 2.0 + 1e-12
    assert np.linalg.norm(np.diff(V, axis=0), axis=1).max() / 0.5 <= 1.0 + 1e-12
    np.testing.assert_array_equal(P[:5], 0.0)
