"""Tiny versions of the scenes: one short sequence per split, so that tests take seconds."""

from __future__ import annotations

import numpy as np
import pytest

from nrio.sim.generate import load_scene_config
from nrio.sim.trajectory import MotionLimits, make_motion, random_goals_in_box

FLIGHT = MotionLimits(
    max_speed=2.0,
    max_accel=1.5,
    knot_spacing=0.5,
    yaw_mode="wander",
    max_yaw_rate=0.8,
    max_yaw_accel=0.8,
    rest=1.0,
)
TROLLEY = MotionLimits(
    max_speed=0.6, max_accel=0.5, knot_spacing=0.5, yaw_mode="follow", max_yaw_rate=1.0, rest=1.0
)


def flight(seed=0, duration=30.0):
    """A multirotor roaming a 20 m x 20 m x 2 m box at up to 2 m/s."""
    rng = np.random.default_rng(seed)
    goals = random_goals_in_box([-10, -10, 1], [10, 10, 3], (0.8, 2.0), rng)
    return make_motion(np.array([0.0, 0.0, 1.5]), goals, duration, FLIGHT, rng, planar=False)


def trolley(seed=0, duration=40.0):
    """A trolley in a 3 m x 3 m box at up to 0.5 m/s."""
    rng = np.random.default_rng(seed)
    goals = random_goals_in_box([-1.5, -1.5], [1.5, 1.5], (0.1, 0.5), rng)
    return make_motion(
        np.zeros(2), goals, duration, TROLLEY, rng, planar=True, reach=0.3, height=0.964
    )


@pytest.fixture
def motions():
    """Motion factories by name, and their limits."""
    return {"flight": (flight, FLIGHT), "trolley": (trolley, TROLLEY)}


def tiny_scene(name: str, duration: float = 20.0, count: int = 1) -> dict:
    """A scene config with ``count`` sequences of ``duration`` s per split.

    Tunnel windows are shrunk to fit: one 6 s window (2 s of it with one anchor left), 3 s from
    the ends.
    """
    over = {"splits": {s: {"count": count, "duration": duration} for s in ("train", "val", "test")}}
    if name == "tunnel":
        over["anchor_loss"] = {
            "windows": {
                "count": 1,
                "duration": 6.0,
                "margin": 3.0,
                "few": {"duration": 2.0, "keep": [1]},
            },
        }
    return load_scene_config(name, over)


@pytest.fixture
def tiny():
    return tiny_scene
