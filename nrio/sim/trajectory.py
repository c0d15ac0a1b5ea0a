"""Smooth, dynamically feasible body motions with exact derivatives (the truth the IMU measures).

Position is a uniform quintic B-spline in W. Its control points come from a steering walk toward
random goals whose per-knot velocity ``V_i = (P_{i+1} - P_i) / h`` is kept within ``max_speed``
and whose velocity change per knot is kept within ``max_accel * h``. For a uniform B-spline the
velocity is itself a B-spline with control points ``V_i`` (and the acceleration one with control
points ``(V_{i+1} - V_i) / h``), so by the convex-hull property the limits hold at every instant,
not only at the knots. The spline's derivatives are exact polynomials.

Orientation is a scipy `RotationSpline` (C2, exact body angular rate) through attitude knots:
yaw only for a planar trolley; for a multirotor the body z axis points along the specific force
(the thrust direction, so roll and pitch follow the acceleration as they must for a quadrotor),
and the yaw either follows the direction of motion or wanders on its own; for a ground vehicle
on gently rolling `Terrain` (`make_ground_motion`) the body z axis is the ground's normal and
the yaw follows the direction of motion.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline
from scipy.spatial.transform import Rotation, RotationSpline

DEGREE = 5  # quintic: continuous jerk and snap, so attitude and angular rate are smooth too
GRAVITY = 9.81  # m/s^2
ROTATION_KNOT_SPACING = 0.1  # s: attitude knots; far finer than the motion's time scales

# A goal source yields (goal position, cruise speed toward it); it is asked for the next goal when
# the walk comes within its reach of the current one.
Goals = Iterator[tuple[np.ndarray, float]]


@dataclass
class Motion:
    """The true motion of the body frame B in W over ``[0, duration]`` seconds.

    Attributes:
        position_spline: B-spline of the position of B in W (metres), vector-valued [3].
        rotation_spline: orientation of B in W (a `RotationSpline`, body-frame angular rate).
        duration: seconds; the splines are defined at least over [0, duration].
        planar: the body moves at a constant height with yaw only.
    """

    position_spline: BSpline
    rotation_spline: RotationSpline
    duration: float
    planar: bool = False

    def __post_init__(self) -> None:
        self._vel = self.position_spline.derivative(1)
        self._acc = self.position_spline.derivative(2)

    def _check(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        if t.size and (t.min() < -1e-9 or t.max() > self.duration + 1e-9):
            raise ValueError(f"times outside the motion's span [0, {self.duration}] s")
        return t

    def position(self, t) -> np.ndarray:
        """p_w [..., 3] (m)."""
        return self.position_spline(self._check(t))

    def velocity(self, t) -> np.ndarray:
        """v_w [..., 3] (m/s), the exact derivative of the position."""
        return self._vel(self._check(t))

    def acceleration(self, t) -> np.ndarray:
        """a_w [..., 3] (m/s^2), kinematic acceleration (gravity not included)."""
        return self._acc(self._check(t))

    def rotation(self, t) -> Rotation:
        """Orientation of B in W (R_wb) at times ``t`` [N]."""
        return self.rotation_spline(self._check(t))

    def angular_rate_b(self, t) -> np.ndarray:
        """omega_b [N, 3] (rad/s): angular rate of B relative to W, expressed in B."""
        return self.rotation_spline(self._check(t), 1)

    def poses(self, t) -> np.ndarray:
        """Poses [N, 7] x y z qx qy qz qw of B in W."""
        t = np.atleast_1d(self._check(t))
        return np.concatenate([self.position(t), self.rotation(t).as_quat()], axis=-1)


# ------------------------------------------------------------------------------ position
def clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """``v`` scaled down to norm ``limit`` if longer (the projection onto a ball)."""
    n = float(np.linalg.norm(v))
    return v if n <= limit else v * (limit / n)


def steer_walk(
    start: np.ndarray,
    goals: Goals,
    num: int,
    spacing: float,
    max_speed: float,
    max_accel: float,
    reach: float,
    rest: int = 0,
) -> np.ndarray:
    """Control points of a bounded-velocity, bounded-acceleration walk toward successive goals.

    Args:
        start: [D] first control point.
        goals: yields (goal [D], cruise speed); the next is taken within ``reach`` of a goal.
        num: number of control points.
        spacing: knot spacing h (s).
        max_speed: bound on |P_{i+1} - P_i| / h.
        max_accel: bound on |V_{i+1} - V_i| / h.
        reach: distance at which a goal counts as reached.
        rest: the first ``rest`` + 1 control points are equal (the body starts at rest).

    Returns:
        [num, D] control points.
    """
    start = np.asarray(start, dtype=np.float64)
    P = np.empty((num, start.size))
    P[0] = start
    v = np.zeros(start.size)
    goal, speed = next(goals)
    dv_max = max_accel * spacing
    for i in range(1, num):
        if i <= rest:
            P[i] = P[i - 1]
            continue
        delta = goal - P[i - 1]
        dist = float(np.linalg.norm(delta))
        if dist < reach:
            goal, speed = next(goals)
            delta = goal - P[i - 1]
            dist = float(np.linalg.norm(delta))
        # Slow down on approach (v^2 = 2 a d) so that a goal near a boundary is not overshot.
        v_des = delta / max(dist, 1e-12) * min(speed, np.sqrt(2.0 * max_accel * dist))
        # Projections onto balls are non-expansive, so |V_{i+1} - V_i| <= dv_max still holds.
        v = clip_norm(v + clip_norm(v_des - v, dv_max), max_speed)
        P[i] = P[i - 1] + v * spacing
    return P


def uniform_bspline(control: np.ndarray, spacing: float, degree: int = DEGREE) -> BSpline:
    """Uniform B-spline whose domain [0, (n - degree) h] starts at its first full knot span."""
    n = len(control)
    if n <= degree:
        raise ValueError(f"need more than {degree} control points, got {n}")
    knots = (np.arange(n + degree + 1) - degree) * spacing
    return BSpline(knots, control, degree, extrapolate=False)


def num_control_points(duration: float, spacing: float, degree: int = DEGREE) -> int:
    """Control points whose uniform B-spline covers [0, duration] with one knot to spare."""
    return int(np.ceil(duration / spacing)) + degree + 1


# --------------------------------------------------------------------------- orientation
def heading_control_points(
    velocity_ctrl: np.ndarray, spacing: float, max_rate: float, min_speed: float
) -> np.ndarray:
    """Yaw control points that follow the direction of motion with a bounded yaw rate.

    The heading of each velocity control point is tracked with steps of at most
    ``max_rate * h`` (so, by the convex-hull property, |yaw rate| <= max_rate), and held while
    the body moves slower than ``min_speed`` (the heading of a near-zero velocity is noise).
    Before the body first moves, the yaw is that of its first motion.
    """
    speed = np.linalg.norm(velocity_ctrl[:, :2], axis=1)
    heading = np.arctan2(velocity_ctrl[:, 1], velocity_ctrl[:, 0])
    moving = speed > min_speed
    yaw = np.empty(len(velocity_ctrl))
    cur = heading[int(np.argmax(moving))] if moving.any() else 0.0
    step = max_rate * spacing
    for i in range(len(yaw)):
        if moving[i]:
            d = (heading[i] - cur + np.pi) % (2 * np.pi) - np.pi
            cur = cur + float(np.clip(d, -step, step))
        yaw[i] = cur
    return yaw


def wander_control_points(
    num: int,
    spacing: float,
    max_rate: float,
    max_accel: float,
    rng: np.random.Generator,
    rest: int = 0,
) -> np.ndarray:
    """Yaw control points that wander on their own: a 1-D steering walk to random yaw goals."""
    yaw0 = rng.uniform(-np.pi, np.pi)

    def goals():
        cur = yaw0
        while True:
            cur = cur + rng.uniform(-np.pi, np.pi)
            yield np.array([cur]), rng.uniform(0.3, 1.0) * max_rate

    return steer_walk(
        np.array([yaw0]), goals(), num, spacing, max_rate, max_accel, reach=0.05, rest=rest
    )[:, 0]


def thrust_attitude(acc_w: np.ndarray, yaw: np.ndarray, gravity: float = GRAVITY) -> Rotation:
    """Attitude of a multirotor: body z along the specific force, body x toward ``yaw``.

    Args:
        acc_w: [K, 3] kinematic accelerations in W.
        yaw: [K] heading of the body x axis (radians about z of W).
    """
    z_b = acc_w + np.array([0.0, 0.0, gravity])  # a - g_w with g_w = (0, 0, -gravity)
    z_b = z_b / np.linalg.norm(z_b, axis=1, keepdims=True)
    x_c = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    y_b = np.cross(z_b, x_c)
    y_b /= np.linalg.norm(y_b, axis=1, keepdims=True)
    x_b = np.cross(y_b, z_b)
    return Rotation.from_matrix(np.stack([x_b, y_b, z_b], axis=-1))


# ------------------------------------------------------------------------------- motions
@dataclass
class MotionLimits:
    """Kinematic limits and spline resolution of a generated motion.

    Attributes:
        max_speed: m/s.
        max_accel: m/s^2.
        knot_spacing: s between B-spline control points (the motion's shortest time scale).
        yaw_mode: ``follow`` (yaw tracks the direction of motion) or ``wander``.
        max_yaw_rate: rad/s.
        max_yaw_accel: rad/s^2 (``wander`` only; ``follow`` is bounded by 2 max_yaw_rate / h).
        rest: seconds at rest at the start (a filter's static initialisation).
    """

    max_speed: float
    max_accel: float
    knot_spacing: float = 0.5
    yaw_mode: str = "follow"
    max_yaw_rate: float = 1.0
    max_yaw_accel: float = 1.0
    rest: float = 1.0

    def __post_init__(self) -> None:
        if self.yaw_mode not in ("follow", "wander"):
            raise ValueError(f"yaw_mode must be 'follow' or 'wander', got {self.yaw_mode!r}")


def make_motion(
    start: np.ndarray,
    goals: Goals,
    duration: float,
    limits: MotionLimits,
    rng: np.random.Generator,
    planar: bool,
    reach: float = 0.5,
    height: float | None = None,
) -> Motion:
    """A motion from a start point and a goal source.

    Args:
        start: [3] (or [2] when planar) start position in W.
        goals: goal source in the same dimension as ``start``.
        duration: seconds.
        limits: kinematic limits.
        rng: draws the wandering yaw.
        planar: a trolley at height ``height``: x, y from the walk, yaw only; otherwise a
            multirotor whose attitude follows its specific force.
        reach: distance (m) at which a goal counts as reached.
    """
    h = limits.knot_spacing
    num = num_control_points(duration, h)
    rest = int(round(limits.rest / h)) + DEGREE
    P = steer_walk(start, goals, num, h, limits.max_speed, limits.max_accel, reach, rest=rest)
    if planar:
        if height is None:
            raise ValueError("a planar motion needs its height")
        P = np.concatenate([P[:, :2], np.full((num, 1), float(height))], axis=1)
    V = np.diff(P, axis=0) / h
    if limits.yaw_mode == "follow":
        yaw_ctrl = heading_control_points(V, h, limits.max_yaw_rate, min_speed=0.05)
        yaw_ctrl = np.append(yaw_ctrl, yaw_ctrl[-1])
    else:
        yaw_ctrl = wander_control_points(
            num, h, limits.max_yaw_rate, limits.max_yaw_accel, rng, rest=rest
        )
    pos = uniform_bspline(P, h)
    yaw = uniform_bspline(yaw_ctrl, h)
    t_end = (num - DEGREE) * h
    t_rot = np.arange(int(np.floor(t_end / ROTATION_KNOT_SPACING)) + 1) * ROTATION_KNOT_SPACING
    if planar:
        rot = Rotation.from_euler("z", yaw(t_rot)[:, None])
    else:
        rot = thrust_attitude(pos.derivative(2)(t_rot), yaw(t_rot))
    return Motion(pos, RotationSpline(t_rot, rot), float(duration), planar=planar)


def random_goals_in_box(
    low: np.ndarray, high: np.ndarray, speed: tuple[float, float], rng: np.random.Generator
) -> Goals:
    """Goals drawn uniformly in an axis-aligned box, each with a cruise speed."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    while True:
        yield rng.uniform(low, high), float(rng.uniform(*speed))


# -------------------------------------------------------------------------- ground vehicle
@dataclass
class Terrain:
    """Gently rolling ground: z = sum_i a_i cos(k_i . xy + phi_i) (m), a sum of plane waves.

    Attributes:
        amplitude: [W] m per wave.
        wavevector: [W, 2] rad/m.
        phase: [W] rad.
    """

    amplitude: np.ndarray
    wavevector: np.ndarray
    phase: np.ndarray

    @classmethod
    def random(
        cls, std: float, wavelength: tuple[float, float], waves: int, rng: np.random.Generator
    ) -> Terrain:
        """``waves`` waves of random direction, wavelength and phase; height std ``std`` (m)."""
        lam = rng.uniform(*wavelength, waves)
        heading = rng.uniform(-np.pi, np.pi, waves)
        k = (2 * np.pi / lam)[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
        amp = np.full(waves, std * np.sqrt(2.0 / max(waves, 1)))  # cos^2 averages 1/2
        return cls(amp, k, rng.uniform(-np.pi, np.pi, waves))

    @classmethod
    def flat(cls) -> Terrain:
        return cls(np.zeros(0), np.zeros((0, 2)), np.zeros(0))

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Ground height [N] (m) at points [N, 2]."""
        return np.cos(np.asarray(xy, float) @ self.wavevector.T + self.phase) @ self.amplitude

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        """d height / d xy [N, 2]."""
        s = -np.sin(np.asarray(xy, float) @ self.wavevector.T + self.phase) * self.amplitude
        return s @ self.wavevector

    def normal(self, xy: np.ndarray) -> np.ndarray:
        """Unit upward normals [N, 3] of the ground at points [N, 2]."""
        g = self.gradient(xy)
        n = np.concatenate([-g, np.ones((len(g), 1))], axis=1)
        return n / np.linalg.norm(n, axis=1, keepdims=True)


def surface_attitude(normal_w: np.ndarray, yaw: np.ndarray) -> Rotation:
    """Attitude of a vehicle on the ground: body z along the normal, body x toward ``yaw``.

    Args:
        normal_w: [K, 3] unit ground normals in W.
        yaw: [K] heading of the body x axis (radians about z of W).
    """
    x_c = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    y_b = np.cross(normal_w, x_c)
    y_b /= np.linalg.norm(y_b, axis=1, keepdims=True)
    x_b = np.cross(y_b, normal_w)
    return Rotation.from_matrix(np.stack([x_b, y_b, normal_w], axis=-1))


def make_ground_motion(
    start: np.ndarray,
    goals: Goals,
    duration: float,
    limits: MotionLimits,
    terrain: Terrain,
    height: float,
    reach: float = 0.5,
) -> Motion:
    """A ground vehicle driving over ``terrain`` with its body origin ``height`` above it.

    The xy walk is that of the planar trolley (bounded speed and acceleration in xy); z follows
    the ground (control points at ``terrain + height``), the body z axis is the ground's normal
    and the yaw follows the direction of motion (``limits.yaw_mode`` must be ``follow``).

    Args:
        start: [2] start position (xy) in W.
        goals: xy goal source.
    """
    if limits.yaw_mode != "follow":
        raise ValueError("a ground vehicle's yaw follows its motion: use yaw mode 'follow'")
    h = limits.knot_spacing
    num = num_control_points(duration, h)
    rest = int(round(limits.rest / h)) + DEGREE
    P = steer_walk(start, goals, num, h, limits.max_speed, limits.max_accel, reach, rest=rest)
    P = np.concatenate([P[:, :2], (terrain.height(P[:, :2]) + float(height))[:, None]], axis=1)
    V = np.diff(P, axis=0) / h
    yaw_ctrl = heading_control_points(V, h, limits.max_yaw_rate, min_speed=0.05)
    yaw_ctrl = np.append(yaw_ctrl, yaw_ctrl[-1])
    pos = uniform_bspline(P, h)
    yaw = uniform_bspline(yaw_ctrl, h)
    t_end = (num - DEGREE) * h
    t_rot = np.arange(int(np.floor(t_end / ROTATION_KNOT_SPACING)) + 1) * ROTATION_KNOT_SPACING
    rot = surface_attitude(terrain.normal(pos(t_rot)[:, :2]), yaw(t_rot))
    return Motion(pos, RotationSpline(t_rot, rot), float(duration), planar=False)
