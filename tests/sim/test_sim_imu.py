import numpy as np
import pytest
from scipy.spatial.transform import Rotation, RotationSpline

from nrio.sim.imu import ImuParams, ideal_imu, imu_times, integrate_imu, simulate_imu
from nrio.sim.trajectory import GRAVITY, Motion, uniform_bspline


def static_motion(duration=100.0, yaw=0.7):
    n = int(duration / 0.5) + 7
    pos = uniform_bspline(np.tile([1.0, 2.0, 3.0], (n, 1)), 0.5)
    t_rot = np.arange(0, duration + 1.0, 0.5)
    rot = RotationSpline(t_rot, Rotation.from_euler("z", np.full((len(t_rot), 1), yaw)))
    return Motion(pos, rot, duration)


@pytest.mark.parametrize("kind", ["flight", "trolley"])
@pytest.mark.parametrize("t0", [2.0, 15.0])
def test_noiseless_imu_integrates_back_to_the_trajectory(motions, kind, t0):
    """The consistency test: 10 s from the true initial state, within 1 cm."""
    m = motions[kind][0](duration=30.0)
    t = t0 + imu_times(10.0, 200.0)
    imu = ideal_imu(m, t)
    p, v, rot = integrate_imu(t, imu, m.position(t[0]), m.velocity(t[0]), m.rotation(t[:1])[0])
    assert np.linalg.norm(p - m.position(t), axis=1).max() < 0.01
    assert np.linalg.norm(v - m.velocity(t), axis=1).max() < 0.005
    assert (rot.inv() * m.rotation(t)).magnitude().max() < 1e-4
    # Not a static stretch: the body really moves in it.
    assert np.linalg.norm(m.position(t[-1]) - m.position(t[0])) > 0.5


def test_body_at_rest_measures_gravity_up_in_w():
    m = static_motion()
    t = imu_times(5.0, 200.0)
    imu = ideal_imu(m, t)
    np.testing.assert_allclose(imu[:, :3], [[0, 0, GRAVITY]] * len(t), atol=1e-12)
    np.testing.assert_allclose(imu[:, 3:], 0, atol=1e-12)


def test_noise_and_bias_match_the_configured_densities():
    params = ImuParams(
        rate=200.0,
        accel_noise_density=2e-3,
        gyro_noise_density=1.7e-4,
        accel_bias_random_walk=3e-3,
        gyro_bias_random_walk=2e-5,
        accel_bias_init=0.03,
        gyro_bias_init=2e-3,
    )
    m = static_motion()
    t = imu_times(100.0, params.rate)
    imu, bias = simulate_imu(m, t, params, np.random.default_rng(0))
    noise = imu - ideal_imu(m, t) - bias
    dt = 1.0 / params.rate
    white = np.array([params.accel_noise_density] * 3 + [params.gyro_noise_density] * 3)
    walk = np.array([params.accel_bias_random_walk] * 3 + [params.gyro_bias_random_walk] * 3)
    # 20001 samples per axis: the sample std is within ~1 % of the truth.
    np.testing.assert_allclose(noise.std(axis=0), white / np.sqrt(dt), rtol=0.03)
    np.testing.assert_allclose(np.diff(bias, axis=0).std(axis=0), walk * np.sqrt(dt), rtol=0.03)
    assert np.abs(noise.mean(axis=0) / (white / np.sqrt(dt))).max() < 0.05


def test_turn_on_bias_spread_over_seeds():
    params = ImuParams(accel_bias_init=0.03, gyro_bias_init=2e-3)
    m = static_motion(duration=1.0)
    t = imu_times(0.1, params.rate)
    b0 = np.array([simulate_imu(m, t, params, np.random.default_rng(s))[1][0] for s in range(400)])
    np.testing.assert_allclose(b0.std(axis=0), [0.03] * 3 + [2e-3] * 3, rtol=0.15)


def test_noiseless_params_give_the_ideal_imu(motions):
    m = motions["flight"][0](duration=5.0)
    t = imu_times(5.0, 200.0)
    imu, bias = simulate_imu(m, t, ImuParams().noiseless(), np.random.default_rng(0))
    np.testing.assert_array_equal(bias, 0)
    np.testing.assert_allclose(imu, ideal_imu(m, t), atol=1e-12)
    assert imu_times(1.0, 200.0)[[1, 3]].tolist() == [0.005, 0.015]  # exact multiples
