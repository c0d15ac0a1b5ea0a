"""Reference per-frame solver on `scipy.optimize.least_squares`, to check and time ULS against.

Slow by design (one scipy call per frame); use `nrio.lsq.uls.solve_poses` for real work.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation


def solve_frame_scipy(
    ranges: np.ndarray,
    mask: np.ndarray,
    anchors_w: np.ndarray,
    tags_b: np.ndarray,
    x0: np.ndarray,
    *,
    planar: bool = False,
    height: float | None = None,
    residual: str = "squared",
    robust: str | None = None,
    robust_scale: float = 0.1,
) -> np.ndarray:
    """Solve one frame; returns the pose [7] (x y z qx qy qz qw).

    Args:
        ranges, mask: [M, A] ranges of this frame and their validity.
        x0: initial parameters: (x, y, yaw) if planar, else (x, y, z, rx, ry, rz) with a
            rotation vector.
    """
    i, j = np.nonzero(mask)
    d = ranges[i, j]
    a = anchors_w[j]
    t = tags_b[i]

    def tag_positions(x):
        if planar:
            c, s = np.cos(x[2]), np.sin(x[2])
            qx = c * t[:, 0] - s * t[:, 1] + x[0]
            qy = s * t[:, 0] + c * t[:, 1] + x[1]
            return np.stack([qx, qy, t[:, 2] + height], axis=-1)
        return Rotation.from_rotvec(x[3:]).apply(t) + x[:3]

    def fun(x):
        dist = np.linalg.norm(tag_positions(x) - a, axis=-1)
        return dist**2 - d**2 if residual == "squared" else dist - d

    loss = {None: "linear", "huber": "huber", "cauchy": "cauchy"}[robust]
    sol = least_squares(
        fun,
        x0,
        loss=loss,
        f_scale=robust_scale,
        method="trf" if robust else "lm",
        xtol=1e-12,
        ftol=1e-12,
        gtol=1e-12,
    )
    x = sol.x
    if planar:
        q = Rotation.from_euler("z", x[2]).as_quat()
        return np.concatenate([x[:2], [height], q])
    return np.concatenate([x[:3], Rotation.from_rotvec(x[3:]).as_quat()])
