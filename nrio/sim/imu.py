"""IMU synthesis from a `Motion`, and a reference strapdown integrator.

Measurement model (Kalibr/EuRoC conventions, continuous-time densities):

    f_b = R_wb^T (a_w - g_w) + b_a + n_a,    w_b = omega_b + b_g + n_g

with g_w = (0, 0, -gravity): a body at rest measures +gravity along the z axis of W. White noise
has per-sample std ``density * sqrt(rate)``; each bias starts at a turn-on value drawn once per
sequence and then random-walks with per-sample increments of std ``random_walk / sqrt(rate)``.
Samples are instantaneous values at the sample times (no anti-aliasing average).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from nrio.sim.trajectory import GRAVITY, Motion


@dataclass
class ImuParams:
    """IMU sample rate and noise (typical MEMS values in conf/scene/*.yaml).

    Attributes:
        rate: Hz.
        accel_noise_density: m/s^2/sqrt(Hz) (velocity random walk).
        gyro_noise_density: rad/s/sqrt(Hz) (angle random walk).
        accel_bias_random_walk: m/s^3/sqrt(Hz).
        gyro_bias_random_walk: rad/s^2/sqrt(Hz).
        accel_bias_init: m/s^2, std of the turn-on accelerometer bias per axis.
        gyro_bias_init: rad/s, std of the turn-on gyroscope bias per axis.
        gravity: m/s^2.
    """

    rate: float = 200.0
    accel_noise_density: float = 2.0e-3
    gyro_noise_density: float = 1.7e-4
    accel_bias_random_walk: float = 3.0e-3
    gyro_bias_random_walk: float = 2.0e-5
    accel_bias_init: float = 0.02
    gyro_bias_init: float = 1.0e-3
    gravity: float = GRAVITY

    def noiseless(self) -> ImuParams:
        """The same rate and gravity with every noise and bias term zero."""
        return ImuParams(
            rate=self.rate,
            accel_noise_density=0.0,
            gyro_noise_density=0.0,
            accel_bias_random_walk=0.0,
            gyro_bias_random_walk=0.0,
            accel_bias_init=0.0,
            gyro_bias_init=0.0,
            gravity=self.gravity,
        )


def imu_times(duration: float, rate: float) -> np.ndarray:
    """Sample times k / rate over [0, duration] (exact multiples, so the CSVs stay short)."""
    return np.arange(int(np.floor(duration * rate + 1e-9)) + 1) / rate


def ideal_imu(motion: Motion, t: np.ndarray, gravity: float = GRAVITY) -> np.ndarray:
    """Noiseless IMU [N, 6]: specific force (m/s^2) and angular rate (rad/s) in B."""
    f_w = motion.acceleration(t) - np.array([0.0, 0.0, -gravity])
    f_b = motion.rotation(t).inv().apply(f_w)
    return np.concatenate([f_b, motion.angular_rate_b(t)], axis=1)


def simulate_imu(
    motion: Motion, t: np.ndarray, params: ImuParams, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Noisy IMU samples at times ``t`` (uniform at ``params.rate``).

    Returns:
        (imu [N, 6], bias [N, 6]): measurements, and the true biases (accel then gyro) in them.
    """
    n = len(t)
    dt = 1.0 / params.rate
    white = np.array([params.accel_noise_density] * 3 + [params.gyro_noise_density] * 3)
    walk = np.array([params.accel_bias_random_walk] * 3 + [params.gyro_bias_random_walk] * 3)
    init = np.array([params.accel_bias_init] * 3 + [params.gyro_bias_init] * 3)
    steps = rng.standard_normal((n, 6)) * (walk * np.sqrt(dt))
    steps[0] = rng.standard_normal(6) * init
    bias = np.cumsum(steps, axis=0)
    noise = rng.standard_normal((n, 6)) * (white / np.sqrt(dt))
    return ideal_imu(motion, t, params.gravity) + bias + noise, bias


def integrate_imu(
    t: np.ndarray,
    imu: np.ndarray,
    p0: np.ndarray,
    v0: np.ndarray,
    rot0: Rotation,
    gravity: float = GRAVITY,
) -> tuple[np.ndarray, np.ndarray, Rotation]:
    """Strapdown integration of IMU samples from an initial state (a reference, not a filter).

    Between samples the angular rate and the world acceleration are taken linear in time: the
    attitude step is exp((w_k + w_k+1) dt / 2 + dt^2 / 12 w_k x w_k+1) (with its coning term),
    velocity and position are integrated exactly for a linear acceleration.

    Returns:
        positions [N, 3], velocities [N, 3] and orientations (R_wb) at the sample times.
    """
    dt = np.diff(t)
    w = imu[:, 3:]
    dtheta = 0.5 * (w[:-1] + w[1:]) * dt[:, None] + np.cross(w[:-1], w[1:]) * (dt**2 / 12)[:, None]
    steps = Rotation.from_rotvec(dtheta).as_matrix()
    R = np.empty((len(t), 3, 3))
    R[0] = rot0.as_matrix()
    for k in range(len(dt)):  # a product of rotations is sequential by nature
        R[k + 1] = R[k] @ steps[k]
    a_w = np.einsum("nij,nj->ni", R, imu[:, :3]) + np.array([0.0, 0.0, -gravity])
    v = np.empty((len(t), 3))
    p = np.empty((len(t), 3))
    v[0], p[0] = v0, p0
    dv = 0.5 * (a_w[:-1] + a_w[1:]) * dt[:, None]
    v[1:] = v0 + np.cumsum(dv, axis=0)
    dp = v[:-1] * dt[:, None] + (2 * a_w[:-1] + a_w[1:]) / 6 * (dt**2)[:, None]
    p[1:] = p0 + np.cumsum(dp, axis=0)
    return p, v, Rotation.from_matrix(R)
