"""The one data model of nrio: a `Sequence` of UWB ranges (and optionally IMU and ground truth).

Frames and units (see docs/data_format.md):
- anchors are positions in W (metres), tags are lever arms in B (metres);
- ranges[k, i, j] is the range (metres) from tag i to anchor j at step time t[k] (seconds),
  valid only where mask[k, i, j] is True (a missing measurement has mask False and range 0);
- IMU samples are body-frame specific force (m/s^2, gravity included) and angular rate (rad/s);
- ground truth is the pose of B in W: position xyz and unit quaternion (x, y, z, w).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

BODY_SIDES = {None: None, "below": -1.0, "above": 1.0}


@dataclass
class Meta:
    """Per-sequence metadata.

    Attributes:
        planar: the body moves in a horizontal plane at a known height (x, y, yaw only).
        height: z of the body origin in W when ``planar`` (metres).
        body_side: ``"below"`` or ``"above"`` the anchors' plane: the installation's prior for
            coplanar anchors, whose ranges fit a pose and its mirror image through their plane
            equally (`nrio.lsq.uls.solve_poses`, option ``side``); None when not known.
        extra: any other keys of meta.yaml, kept verbatim (e.g. simulator labels).
    """

    planar: bool = False
    height: float | None = None
    body_side: str | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.body_side not in BODY_SIDES:
            raise ValueError(
                f"key 'body_side' must be 'below' or 'above' (or absent), not {self.body_side!r}"
            )

    @property
    def side(self) -> float | None:
        """``body_side`` as ULS's ``side``: -1 below, +1 above, None unknown."""
        return BODY_SIDES[self.body_side]

    def to_dict(self) -> dict:
        out = {"planar": bool(self.planar)}
        if self.height is not None:
            out["height"] = float(self.height)
        if self.body_side is not None:
            out["body_side"] = self.body_side
        out.update(self.extra)
        return out

    @classmethod
    def from_dict(cls, d: dict | None) -> Meta:
        d = dict(d or {})
        planar = bool(d.pop("planar", False))
        height = d.pop("height", None)
        side = d.pop("body_side", None)
        return cls(
            planar=planar,
            height=None if height is None else float(height),
            body_side=side,
            extra=d,
        )


@dataclass
class Sequence:
    """One recording: anchors, tags, ranges per step, optional IMU and ground truth.

    Shapes: A anchors, M tags, T range steps, N IMU samples, G ground-truth samples.
    """

    name: str
    anchor_ids: list[str]
    anchors_w: np.ndarray  # [A, 3] anchor positions in W
    tag_ids: list[str]
    tags_b: np.ndarray  # [M, 3] tag lever arms in B
    t: np.ndarray  # [T] step times, strictly increasing
    ranges: np.ndarray  # [T, M, A] metres, 0 where not measured
    mask: np.ndarray  # [T, M, A] bool, True where measured
    imu_t: np.ndarray | None = None  # [N]
    imu: np.ndarray | None = None  # [N, 6] ax ay az (m/s^2), wx wy wz (rad/s) in B
    gt_t: np.ndarray | None = None  # [G]
    gt: np.ndarray | None = None  # [G, 7] x y z qx qy qz qw, pose of B in W
    meta: Meta = field(default_factory=Meta)

    def __post_init__(self) -> None:
        self.anchors_w = np.asarray(self.anchors_w, dtype=np.float64).reshape(-1, 3)
        self.tags_b = np.asarray(self.tags_b, dtype=np.float64).reshape(-1, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        self.ranges = np.asarray(self.ranges, dtype=np.float64)
        self.mask = np.asarray(self.mask, dtype=bool)
        self.anchor_ids = [str(a) for a in self.anchor_ids]
        self.tag_ids = [str(a) for a in self.tag_ids]
        T, M, A = len(self.t), len(self.tag_ids), len(self.anchor_ids)
        _check_shape("anchors_w", self.anchors_w, (A, 3))
        _check_shape("tags_b", self.tags_b, (M, 3))
        _check_shape("ranges", self.ranges, (T, M, A))
        _check_shape("mask", self.mask, (T, M, A))
        if (self.imu is None) != (self.imu_t is None):
            raise ValueError(f"sequence {self.name!r}: imu and imu_t must be given together")
        if self.imu is not None:
            self.imu_t = np.asarray(self.imu_t, dtype=np.float64).reshape(-1)
            self.imu = np.asarray(self.imu, dtype=np.float64)
            _check_shape("imu", self.imu, (len(self.imu_t), 6))
        if (self.gt is None) != (self.gt_t is None):
            raise ValueError(f"sequence {self.name!r}: gt and gt_t must be given together")
        if self.gt is not None:
            self.gt_t = np.asarray(self.gt_t, dtype=np.float64).reshape(-1)
            self.gt = np.asarray(self.gt, dtype=np.float64)
            _check_shape("gt", self.gt, (len(self.gt_t), 7))
        self._check_values()
        # Invalid entries carry 0 so that no NaN can leak into arithmetic downstream.
        self.ranges = np.where(self.mask, self.ranges, 0.0)

    def _check_values(self) -> None:
        """No NaN/inf where data are used, times strictly increasing, valid ranges positive."""
        where = f"sequence {self.name!r}"
        for key in ("anchors_w", "tags_b", "t", "imu_t", "imu", "gt_t", "gt"):
            v = getattr(self, key)
            if v is not None and not np.isfinite(v).all():
                i = np.unravel_index(int(np.argmax(~np.isfinite(v))), v.shape)
                raise ValueError(f"{where}: {key} has a non-finite value at index {tuple(i)}")
        for key in ("t", "imu_t", "gt_t"):
            v = getattr(self, key)
            if v is not None and len(v) > 1 and not (np.diff(v) > 0).all():
                i = int(np.argmax(np.diff(v) <= 0)) + 1
                raise ValueError(
                    f"{where}: {key} is not strictly increasing at index {i} "
                    f"({float(v[i - 1]):.6f} then {float(v[i]):.6f})"
                )
        r = self.ranges[self.mask]
        bad = ~(np.isfinite(r) & (r > 0))
        if bad.any():
            k, i, j = (int(x[np.argmax(bad)]) for x in np.nonzero(self.mask))
            raise ValueError(
                f"{where}: valid range at step {k}, tag {self.tag_ids[i]!r}, anchor "
                f"{self.anchor_ids[j]!r} is {float(self.ranges[k, i, j])!r} (must be finite and "
                "> 0; mark a missing measurement with mask False)"
            )

    # ------------------------------------------------------------------ sizes
    @property
    def num_steps(self) -> int:
        return len(self.t)

    @property
    def num_tags(self) -> int:
        return len(self.tag_ids)

    @property
    def num_anchors(self) -> int:
        return len(self.anchor_ids)

    @property
    def has_imu(self) -> bool:
        return self.imu is not None

    @property
    def has_gt(self) -> bool:
        return self.gt is not None

    def __len__(self) -> int:
        return self.num_steps

    def __repr__(self) -> str:
        dur = float(self.t[-1] - self.t[0]) if len(self.t) else 0.0
        return (
            f"Sequence({self.name!r}, steps={self.num_steps}, tags={self.num_tags}, "
            f"anchors={self.num_anchors}, duration={dur:.1f}s, imu={self.has_imu}, "
            f"gt={self.has_gt}, planar={self.meta.planar})"
        )

    # ------------------------------------------------------------- derived data
    def gt_at_steps(self) -> np.ndarray:
        """Ground-truth poses [T, 7] at the step times, interpolated (linear + slerp).

        Raises:
            ValueError: if there is no ground truth or a step lies outside its time span.
        """
        from nrio.geometry.poses import interpolate_poses

        if self.gt is None:
            raise ValueError(f"sequence {self.name!r} has no ground truth")
        return interpolate_poses(self.gt_t, self.gt, self.t)

    def gt_covered(self, tol: float = 1e-6) -> np.ndarray:
        """[T] True at the steps inside the ground truth's time span (all False without one)."""
        if self.gt_t is None:
            return np.zeros(self.num_steps, dtype=bool)
        return (self.t >= self.gt_t[0] - tol) & (self.t <= self.gt_t[-1] + tol)

    def within_gt(self) -> Sequence:
        """The steps inside the ground truth's time span (the sequence itself if all are), under
        the same name: what training and fitting use.

        Raises:
            ValueError: if there is no ground truth or no step lies inside its span.
        """
        covered = self.gt_covered()
        if covered.all():
            return self
        if not covered.any():
            what = "has no ground truth" if self.gt_t is None else "has no step inside its span"
            raise ValueError(f"sequence {self.name!r} {what}")
        k = np.flatnonzero(covered)
        return self.time_slice(int(k[0]), int(k[-1]) + 1, name=self.name)

    def time_slice(self, start: int, stop: int, name: str | None = None) -> Sequence:
        """Steps ``start:stop`` with the IMU and ground truth samples of that time span."""
        t = self.t[start:stop]
        if len(t) == 0:
            raise ValueError(f"sequence {self.name!r}: empty slice {start}:{stop}")
        t0, t1 = t[0], t[-1]
        kw = {}
        if self.imu is not None:
            # IMU samples since the previous step belong to the first step of the slice.
            t_prev = self.t[start - 1] if start > 0 else -np.inf
            sel = (self.imu_t > t_prev) & (self.imu_t <= t1)
            kw.update(imu_t=self.imu_t[sel], imu=self.imu[sel])
        if self.gt is not None:
            # Keep one sample either side so that interpolation covers the slice.
            i0 = max(int(np.searchsorted(self.gt_t, t0, side="right")) - 1, 0)
            i1 = min(int(np.searchsorted(self.gt_t, t1, side="left")) + 1, len(self.gt_t))
            kw.update(gt_t=self.gt_t[i0:i1], gt=self.gt[i0:i1])
        return dataclasses.replace(
            self,
            name=name or f"{self.name}[{start}:{stop}]",
            t=t,
            ranges=self.ranges[start:stop],
            mask=self.mask[start:stop],
            **kw,
        )

    def fraction_slice(self, start: float, stop: float, name: str | None = None) -> Sequence:
        """The part of the sequence between two fractions of its steps, e.g. (0.85, 1.0)."""
        if not (0.0 <= start < stop <= 1.0):
            raise ValueError(
                f"fraction slice must satisfy 0 <= start < stop <= 1, got {start}:{stop}"
            )
        n = self.num_steps
        return self.time_slice(int(round(start * n)), int(round(stop * n)), name=name)


def _check_shape(name: str, arr: np.ndarray, shape: tuple[int, ...]) -> None:
    if arr.shape != shape:
        raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
