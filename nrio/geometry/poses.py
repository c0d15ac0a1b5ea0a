"""Pose utilities (numpy side). Poses are [..., 7] arrays: x y z qx qy qz qw (B in W).

Rotations use scipy's `Rotation` (scalar-last quaternions, the same convention as roma and TUM),
so no hand-written quaternion algebra lives here.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def interpolate_poses(
    t_src: np.ndarray, poses: np.ndarray, t_query: np.ndarray, tol: float = 1e-6
) -> np.ndarray:
    """Interpolate poses [G, 7] at times t_src onto t_query: linear position, slerp rotation.

    Raises:
        ValueError: if a query time lies outside [t_src[0], t_src[-1]] (beyond ``tol`` seconds).
    """
    t_src = np.asarray(t_src, dtype=np.float64)
    t_query = np.asarray(t_query, dtype=np.float64)
    if len(t_src) == 0:
        raise ValueError("no poses to interpolate")
    if t_query.size and (t_query.min() < t_src[0] - tol or t_query.max() > t_src[-1] + tol):
        raise ValueError(
            f"query times [{t_query.min():.6f}, {t_query.max():.6f}] s lie outside the "
            f"ground-truth span [{t_src[0]:.6f}, {t_src[-1]:.6f}] s"
        )
    tq = np.clip(t_query, t_src[0], t_src[-1])
    if len(t_src) == 1:
        return np.repeat(poses[:1], len(tq), axis=0)
    pos = np.stack([np.interp(tq, t_src, poses[:, i]) for i in range(3)], axis=-1)
    rot = Slerp(t_src, Rotation.from_quat(poses[:, 3:7]))(tq)
    return np.concatenate([pos, rot.as_quat()], axis=-1)


def yaw_to_quat(yaw: np.ndarray) -> np.ndarray:
    """Quaternions [..., 4] (x, y, z, w) of rotations about z by ``yaw`` radians."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack(
        [np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], axis=-1
    )


def quat_to_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw (rotation about z, radians) of quaternions [..., 4] (x, y, z, w), ZYX convention."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def tag_positions_w(poses: np.ndarray, tags_b: np.ndarray) -> np.ndarray:
    """Tag positions in W [T, M, 3] from body poses [T, 7] and lever arms [M, 3]."""
    rot = Rotation.from_quat(poses[:, 3:7]).as_matrix()  # [T, 3, 3]
    return np.einsum("tij,mj->tmi", rot, tags_b) + poses[:, None, :3]
