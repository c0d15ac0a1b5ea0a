"""On-robot use: a trained model as a streaming localizer, one UWB step at a time.

```python
from nrio.localizer import Localizer
loc = Localizer.from_checkpoint("outputs/train/.../checkpoints/best.ckpt", anchors_w, tags_b)
for t, ranges, imu_t, imu in stream:          # ranges [M, A] (NaN or mask for missing)
    pose = loc.step(t, ranges, imu_t=imu_t, imu=imu)   # [7]: x y z qx qy qz qw in W
```
Per step it does what the offline pipeline does for a whole sequence (`prepare_sequence` +
`run_online`): the nominal frame from the anchors in range, the ULS prior of that frame, the IMU
samples since the previous step, then one `RangingOdometry.step`. The same inputs give the same
poses as `run_online` (tested). Until ULS first solves a frame there is no estimate to start
from: `step` returns the ULS pose and `valid` is False.

Asynchronous ranges (a radio that ranges one anchor at a time): with ``resample_hz`` (taken
from the checkpoint of a model trained with ``data.resample_hz``) feed each range, or any
ranges that share a timestamp, to ``add`` as they arrive; it assembles steps at that rate the
way the offline pipeline does (`nrio.data.steps`: each pair's latest range at most
``resample_max_age_s`` old) and returns the pose of every step completed::

    loc = Localizer.from_checkpoint(ckpt, anchors_w, tags_b)       # resample_hz from it
    for t, ranges, mask, imu_t, imu in stream:     # in time order; either part may be empty
        for t_step, pose in loc.add(t, ranges, mask, imu_t=imu_t, imu=imu):
            ...
    for t_step, pose in loc.flush(): ...           # the steps up to the last input

A model trained with ``range_bias`` (ranges corrected per tag-anchor pair) needs the ids of the
tags and anchors, in the order of ``tags_b`` / ``anchors_w``, to look its biases up:
``Localizer.from_checkpoint(ckpt, anchors_w, tags_b, tag_ids, anchor_ids)``; with
``range_bias=installation`` the surveyed ``anchors_w`` are moved by the offsets the training
fitted.

The one-frame ULS runs in numpy (`nrio.lsq.frame.FrameSolver` from the linear initialisation
of `solve_poses`, ported in `linear_init`): `solve_poses` is built for many frames, and on one
frame its per-call torch overhead was most of a step (``uls_solver="torch"`` keeps it).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import roma
import torch
from hydra.utils import instantiate

from nrio.data.sequence import Meta
from nrio.data.steps import RangeHold
from nrio.data.steps import check_options as check_step_options
from nrio.geometry.nominal import NominalFrameTracker, anchor_plane
from nrio.lsq.bias import PairBias
from nrio.lsq.frame import FrameSolver, _matrix_to_quat, _quat_to_matrix
from nrio.lsq.uls import (
    MIRROR_THRESHOLD,
    MIRROR_TOL,
    STATUS_OK,
    resolve_mirror,
    solve_poses,
)
from nrio.models.fusion import RangingOdometry
from nrio.training.prepare import imu_sample_weights

CHECKPOINT_KEY = "nrio"  # what NRIOModule adds to its checkpoints: the model's config


def load_model(path: str | Path) -> tuple[RangingOdometry, dict]:
    """The trained model of a checkpoint written by ``nrio-train`` and its saved config."""
    from nrio.training.checkpoint_io import CorruptCheckpointError, load_checkpoint

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ckpt = load_checkpoint(path)  # as data: a checkpoint that could run code is refused
    except CorruptCheckpointError as e:  # truncated, not a checkpoint, or unsafe
        raise ValueError(f"checkpoint {path} cannot be read: {e}") from e
    info = ckpt.get(CHECKPOINT_KEY) if isinstance(ckpt, dict) else None
    if not info or "model" not in info:
        raise ValueError(
            f"checkpoint {path} has no '{CHECKPOINT_KEY}' entry with the model config "
            "(was it written by nrio-train?)"
        )
    model = instantiate(info["model"])
    prefix = "model."
    state = {k[len(prefix) :]: v for k, v in ckpt["state_dict"].items() if k.startswith(prefix)}
    model.load_state_dict(state)
    model.eval()
    return model, info


class Localizer:
    """A streaming estimator around a trained `RangingOdometry`.

    Args:
        model: the trained model.
        anchors_w: [A, 3] anchor positions in W; tags_b: [M, 3] tag lever arms in B.
        planar, height: planar operation at a known body height (as `Meta`).
        body_side: ``"below"`` / ``"above"`` the anchors' plane (as `Meta`): ULS's ``side``
            unless ``uls`` gives one.
        uls: keyword arguments of the ULS prior (`solve_poses`; the training run's
            ``prior_uls``).
        first_step_dt: seconds assumed for the first step (default: 1 / the IMU span of it).
        max_imu_gap: integration weight cap of one IMU sample (as `imu_per_step`).
        uls_solver: ``"frame"`` (numpy, default) or ``"torch"`` (`solve_poses` on one frame;
            same results to the solver tolerance, several times slower).
        range_bias: [M, A] bias (m) removed from every range before the model reads it, for a
            model trained with ``range_bias`` (`from_checkpoint` builds it from the
            checkpoint's table and the tag and anchor ids).
        resample_hz, resample_max_age_s: the step assembly of ``add`` (`nrio.data.steps`;
            `from_checkpoint` takes the training run's ``data.resample_hz``).
    """

    def __init__(
        self,
        model: RangingOdometry,
        anchors_w: np.ndarray,
        tags_b: np.ndarray,
        planar: bool = False,
        height: float | None = None,
        uls: dict | None = None,
        body_side: str | None = None,
        first_step_dt: float | None = None,
        max_imu_gap: float = 0.1,
        uls_solver: str = "frame",
        range_bias: np.ndarray | None = None,
        resample_hz: float | None = None,
        resample_max_age_s: float = 0.25,
    ):
        self.model = model.eval()
        self.anchors_w = np.asarray(anchors_w, dtype=np.float64)
        self.tags_b = np.asarray(tags_b, dtype=np.float64)
        self.planar, self.height = bool(planar), height
        shape = (len(self.tags_b), len(self.anchors_w))
        self.range_bias = None if range_bias is None else np.asarray(range_bias, np.float64)
        if self.range_bias is not None and self.range_bias.shape != shape:
            raise ValueError(
                f"range_bias must be [tags, anchors] = {shape}, got {self.range_bias.shape}"
            )
        self.uls = dict(uls or {})
        if self.uls.get("side") is None:
            self.uls["side"] = Meta(body_side=body_side).side
        self.first_step_dt, self.max_imu_gap = first_step_dt, max_imu_gap
        self.dtype = next(model.parameters()).dtype
        f = self.dtype
        self._static = {
            "anchors_w": torch.from_numpy(self.anchors_w).to(f)[None],
            "tags_b": torch.from_numpy(self.tags_b).to(f)[None],
            "tag_valid": torch.ones(1, len(self.tags_b), dtype=torch.bool),
            "planar": torch.tensor([self.planar]),
            "height": torch.tensor([float(height or 0.0)], dtype=f),
        }
        self._anchors_t = torch.from_numpy(self.anchors_w)
        self._tags_t = torch.from_numpy(self.tags_b)
        if uls_solver not in ("frame", "torch"):
            raise ValueError(f"uls_solver must be 'frame' or 'torch', not {uls_solver!r}")
        self.uls_solver = uls_solver
        self._no_uls = (
            torch.zeros(1, 7, dtype=torch.float64),
            torch.eye(3, dtype=f)[None],
            torch.zeros(1, dtype=torch.bool),
        )
        if uls_solver == "frame":
            self._frame = _FrameULS(self.anchors_w, self.tags_b, self.planar, height, self.uls)
        if resample_hz is not None:
            check_step_options(resample_hz, resample_max_age_s)
        self.resample_hz, self.resample_max_age_s = resample_hz, float(resample_max_age_s)
        self.reset()

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, anchors_w, tags_b, tag_ids=None, anchor_ids=None, **kw
    ) -> Localizer:
        """A trained checkpoint as a Localizer. ``tag_ids`` / ``anchor_ids`` (in the order of
        ``tags_b`` / ``anchors_w``) are needed by a model trained with ``range_bias``: its
        per-pair biases (and anchor offsets, ``installation``) are looked up by them."""
        model, info = load_model(path)
        kw.setdefault("uls", info.get("prior_uls") or {})
        for key, value in (info.get("steps") or {}).items():  # the training's step assembly
            kw.setdefault(key, value)
        bias = PairBias.from_records(info.get("range_bias"))
        if bias is not None and "range_bias" not in kw:
            if tag_ids is None or anchor_ids is None:
                raise ValueError(
                    f"{path}: the model was trained on ranges corrected per tag-anchor pair "
                    "(range_bias); pass tag_ids and anchor_ids to look its biases up"
                )
            if len(tag_ids) != len(tags_b) or len(anchor_ids) != len(anchors_w):
                raise ValueError("tag_ids / anchor_ids must match tags_b / anchors_w in length")
            kw["range_bias"] = bias.table_for(list(tag_ids), list(anchor_ids))
            # range_bias=installation: the anchors where the training fitted them
            anchors_w = np.asarray(anchors_w, np.float64) + bias.anchor_offsets_for(anchor_ids)
        return cls(model, anchors_w, tags_b, **kw)

    def reset(self) -> None:
        """Forget the past: the next step starts again from ULS."""
        self.state = None
        self.valid = False
        self._t_prev: float | None = None
        self._imu_t_prev: float | None = None
        self._tracker = NominalFrameTracker(self.anchors_w)
        shape = (len(self.tags_b), len(self.anchors_w))
        self._hold = RangeHold(*shape, self.resample_max_age_s)
        self._next_step: float | None = None  # the next step time of ``add``
        self._last_t: float | None = None
        self._imu_t: list[float] = []
        self._imu: list[np.ndarray] = []

    # ------------------------------------------------------------- asynchronous input
    def add(
        self,
        t: float,
        ranges: np.ndarray | None = None,
        mask: np.ndarray | None = None,
        imu_t: np.ndarray | None = None,
        imu: np.ndarray | None = None,
    ) -> list[tuple[float, np.ndarray]]:
        """Input as it arrives, in time order: ranges [M, A] measured at ``t`` (mask: which;
        default finite positive ones) and/or IMU samples. Returns (step time, pose) of each
        step before ``t``, which no later input can change (the step assembly of
        `nrio.data.steps`, at ``resample_hz``)."""
        if self.resample_hz is None:
            raise ValueError(
                "Localizer.add assembles steps from asynchronous ranges: give resample_hz "
                "(or a checkpoint trained with data.resample_hz); step() takes whole steps"
            )
        t = float(t)
        if self._last_t is not None and t < self._last_t:
            raise ValueError(
                f"Localizer.add: t={t:.6f} is before the last input ({self._last_t:.6f})"
            )
        if imu_t is not None and len(imu_t):
            self._imu_t.extend(np.asarray(imu_t, np.float64).reshape(-1).tolist())
            self._imu.extend(np.asarray(imu, np.float64).reshape(-1, 6))
        out = self._steps_before(t, inclusive=False)
        if ranges is not None:
            ranges = np.asarray(ranges, dtype=np.float64)
            if mask is None:
                mask = np.isfinite(ranges) & (ranges > 0)
            self._hold.add(t, ranges, mask)
            if self._next_step is None:
                self._next_step = math.ceil(t * self.resample_hz - 1e-9) / self.resample_hz
        self._last_t = t
        return out

    def flush(self) -> list[tuple[float, np.ndarray]]:
        """The steps up to the last input's time (at the end of a stream)."""
        if self._last_t is None:
            return []
        return self._steps_before(self._last_t, inclusive=True)

    def _steps_before(self, t: float, inclusive: bool) -> list[tuple[float, np.ndarray]]:
        out = []
        hz = self.resample_hz
        while self._next_step is not None and (
            self._next_step < t - 1e-9 or (inclusive and self._next_step <= t + 1e-9)
        ):
            s = self._next_step
            ranges, mask = self._hold.step(s)
            n = int(np.searchsorted(np.asarray(self._imu_t), s, side="right"))
            imu_t, imu = np.asarray(self._imu_t[:n]), np.asarray(self._imu[:n]).reshape(-1, 6)
            del self._imu_t[:n], self._imu[:n]
            out.append((s, self.step(s, ranges, mask, imu_t=imu_t, imu=imu)))
            self._next_step = round(s * hz + 1) / hz
        return out

    # ------------------------------------------------------------------------ one step
    @torch.inference_mode()
    def step(
        self,
        t: float,
        ranges: np.ndarray,
        mask: np.ndarray | None = None,
        imu_t: np.ndarray | None = None,
        imu: np.ndarray | None = None,
    ) -> np.ndarray:
        """The pose [7] (x y z qx qy qz qw, B in W) at time ``t``.

        Args:
            ranges: [M, A] ranges (m) of this step; mask: [M, A] validity (default: finite
                positive ranges).
            imu_t, imu: the IMU samples since the previous step ([n], [n, 6] specific force and
                rate in B); needed by the IR variants.
        """
        ranges = np.asarray(ranges, dtype=np.float64)
        if mask is None:
            mask = np.isfinite(ranges) & (ranges > 0)
        mask = np.asarray(mask, dtype=bool)
        shape = (len(self.tags_b), len(self.anchors_w))
        if ranges.shape != shape or mask.shape != shape:
            raise ValueError(f"ranges and mask must be [tags, anchors] = {shape}")
        if self.range_bias is not None:
            ranges = ranges - self.range_bias
        ranges = np.where(mask, ranges, 0.0)
        f = self.dtype
        c, Rn = self._tracker.update(mask.any(axis=0))
        if self.state is not None and not self.model.use_ls:
            # UG / IR-UG read the ULS pose only to start from: no solve once running.
            uls_pose, uls_R, uls_valid = self._no_uls
        elif self.uls_solver == "frame":
            pose, ok = self._frame.solve(ranges, mask)
            uls_pose = torch.from_numpy(pose)[None]
            uls_R = torch.from_numpy(_quat_to_matrix(pose[3:])).to(f)[None]
            uls_valid = torch.tensor([ok])
        else:
            uls = solve_poses(
                torch.from_numpy(ranges)[None],
                torch.from_numpy(mask)[None],
                self._anchors_t,
                self._tags_t,
                planar=self.planar,
                height=self.height,
                **self.uls,
            )
            uls_pose, uls_valid = uls.poses, uls.valid
            uls_R = roma.unitquat_to_rotmat(uls.poses[:, 3:]).to(f)
        x = dict(self._static)
        x.update(
            n_center=torch.from_numpy(c).to(f)[None],
            n_rot=torch.from_numpy(Rn).to(f)[None],
            ranges=torch.from_numpy(ranges).to(f)[None],
            mask=torch.from_numpy(mask)[None],
            uls_pos_w=uls_pose[:, :3].to(f),
            uls_R_w=uls_R,
            uls_valid=uls_valid,
        )
        dt = self._step_dt(t, imu_t)
        if self.model.uses_imu:
            x.update(self._imu_inputs(imu_t, imu, dt))
        self._t_prev = float(t)
        if self.state is None:
            if not bool(uls_valid[0]):  # nothing to start from yet
                return uls_pose[0].double().numpy()
            f_b = None
            if self.model.uses_imu:
                f_b = self.model.mean_specific_force(x["imu"], x["imu_mask"])
            self.state = self.model.initial_state(
                x["uls_pos_w"], x["uls_R_w"], f_b=f_b, n_rot=x["n_rot"]
            )
            self.valid = True
        self.state, _ = self.model.step(self.state, x)
        R = self.state["R"][0].double().numpy()
        pose = np.concatenate([self.state["p"][0].double().numpy(), _matrix_to_quat(R)])
        if not np.isfinite(pose).all():
            raise FloatingPointError(f"{self.model.name}: non-finite pose at t={t}")
        return pose

    def _step_dt(self, t: float, imu_t: np.ndarray | None) -> float:
        if self._t_prev is not None:
            return float(t) - self._t_prev
        if self.first_step_dt is not None:
            return float(self.first_step_dt)
        if imu_t is not None and len(imu_t) > 1:
            return float(imu_t[-1] - imu_t[0]) * len(imu_t) / (len(imu_t) - 1)
        return 0.1

    def _imu_inputs(self, imu_t, imu, dt: float) -> dict[str, torch.Tensor]:
        f = self.dtype
        if imu is None or imu_t is None or len(imu_t) == 0:  # no sample: a masked empty slot
            samples, weights, mask = np.zeros((1, 6)), np.zeros(1), np.zeros(1, dtype=bool)
        else:
            imu_t = np.asarray(imu_t, dtype=np.float64).reshape(-1)
            samples = np.asarray(imu, dtype=np.float64).reshape(len(imu_t), 6)
            weights = imu_sample_weights(imu_t, self._imu_t_prev, self.max_imu_gap)
            mask = np.ones(len(imu_t), dtype=bool)
            self._imu_t_prev = float(imu_t[-1])
        return {
            "imu": torch.from_numpy(samples).to(f)[None],
            "imu_dt": torch.from_numpy(weights).to(f)[None],
            "imu_mask": torch.from_numpy(mask)[None],
            "step_dt": torch.tensor([dt], dtype=f),
        }


# ------------------------------------------------------------------------ one-frame ULS
class _FrameULS:
    """`solve_poses` on one frame in numpy: its linear initialisation, then `FrameSolver`, and
    for coplanar anchors the same mirror-image test (`resolve_mirror`)."""

    def __init__(self, anchors_w, tags_b, planar: bool, height, uls: dict):
        kw = dict(uls)
        side = kw.pop("side", None)
        self.side = None if side is None else float(side)
        self.mirror_threshold = float(kw.pop("mirror_threshold", MIRROR_THRESHOLD))
        self.mirror_tol = float(kw.pop("mirror_tol", MIRROR_TOL))
        for k in ("dtype", "moments"):  # numerics of the batched solver only
            kw.pop(k, None)
        if kw.pop("init", None) is not None:
            raise ValueError("the Localizer's ULS starts from its linear initialisation")
        kw.setdefault("residual", "squared")
        kw.setdefault("robust", None)
        kw.setdefault("robust_scale", 0.1)
        kw.setdefault("max_dop", 100.0)
        self.solver = FrameSolver(anchors_w, tags_b, planar=planar, height=height, **kw)
        self.anchors, self.tags = anchors_w, tags_b
        self.planar, self.height = planar, height
        self.plane = anchor_plane(anchors_w)  # centre, axes, spreads, coplanar
        self.mirrored = self.plane[3] and not planar
        self.system = _LinearTags.of(anchors_w, tags_b, planar, height, self.plane)

    def solve(self, ranges: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, bool]:
        first = -1.0 if self.side is None else self.side
        pose, status = self._solve_from(ranges, mask, first)
        if not self.mirrored:
            return pose, status == STATUS_OK
        center, normal = self.plane[0], self.plane[1][:, 2]
        q = self.solver.tags_w(pose)
        reflected = q - 2 * ((q - center) @ normal)[:, None] * normal
        if len(self.tags) >= 3 and self.solver.rotation:
            R, p = rigid_fit(self.tags, reflected)
            start = np.concatenate([p, _matrix_to_quat(R)])
        else:
            p = pose[:3] - 2 * ((pose[:3] - center) @ normal) * normal
            start = np.concatenate([p, pose[3:]])
        pose_m, status_m, _, _ = self.solver.solve(ranges, mask, start)
        q_m = self.solver.tags_w(pose_m)
        take, ambiguous = resolve_mirror(
            self.solver.range_ssr(pose, ranges, mask),
            self.solver.range_ssr(pose_m, ranges, mask),
            int(mask.sum()) - self.solver.dof,
            float(np.linalg.norm(q - q_m, axis=-1).max()),
            float((pose[:3] - center) @ normal),
            float((pose_m[:3] - center) @ normal),
            self.side,
            self.mirror_threshold,
            self.mirror_tol,
        )
        if take:
            pose, status = pose_m, status_m
        return pose, status == STATUS_OK and not ambiguous

    def _solve_from(self, ranges, mask, side: float):
        init = linear_init(
            ranges,
            mask,
            self.anchors,
            self.tags,
            self.planar,
            self.height,
            side,
            self.plane,
            self.system,
            self.solver.rotation,
        )
        pose, status, _, _ = self.solver.solve(ranges, mask, init)
        return pose, status


class _LinearTags:
    """`nrio.lsq.uls._linear_tag_positions` for one frame, with what depends on the anchors
    (and, planar, the tags' heights) computed once: ``__call__(ranges, mask)`` -> q [M,3],
    usable [M], the last unknown [M]."""

    def __init__(self, anchors: np.ndarray, tags_z: np.ndarray | None = None):
        if tags_z is not None:
            a_xy = anchors[:, :2]
            self.rows = np.concatenate([-2 * a_xy, np.ones((len(anchors), 1))], axis=1)
            dz2 = (tags_z[:, None] - anchors[None, :, 2]) ** 2
            self.b0 = -dz2 - (a_xy**2).sum(-1)  # [M,A]
            self.need = 3
        else:
            self.rows = np.concatenate([-2 * anchors, np.ones((len(anchors), 1))], axis=1)
            self.b0 = -(anchors**2).sum(-1)  # [A]
            self.need = 4
        self.tags_z = tags_z
        n = self.n = self.rows.shape[1]
        self.outer = (self.rows[:, :, None] * self.rows[:, None, :]).reshape(len(self.rows), -1)
        self.eye = 1e-9 * np.eye(n)

    @classmethod
    def of(cls, anchors, tags_b, planar: bool, height, plane) -> _LinearTags:
        """The system `linear_init` solves: planar, the tags at their known heights; 6-DoF, in
        the anchors' principal frame (``plane``: `anchor_plane`), with the out-of-plane
        coordinate solved from the squared norm where the anchors are coplanar."""
        if planar:
            return cls(anchors, tags_b[:, 2] + height)
        center, R_f, _, flat = plane
        return cls((anchors - center) @ R_f, np.zeros(len(tags_b)) if flat else None)

    def __call__(self, ranges, mask):
        w = mask.astype(np.float64)
        AtA = (w @ self.outer).reshape(-1, self.n, self.n)
        Atb = (w * (ranges**2 + self.b0)) @ self.rows
        scale = np.maximum(np.einsum("mii->m", AtA) / self.n, 1.0)[:, None, None]
        sol = np.linalg.solve(AtA + scale * self.eye, Atb[..., None])[..., 0]
        usable = mask.sum(-1) >= self.need
        if self.tags_z is not None:
            q = np.concatenate([sol[:, :2], self.tags_z[:, None]], axis=1)
        else:
            q = sol[:, :3]
        return np.where(usable[:, None], q, 0.0), usable, sol[:, -1]


def rigid_fit(tags_b: np.ndarray, q: np.ndarray, w: np.ndarray | None = None):
    """Weighted Kabsch: the rotation [3,3] and position [3] with q ~ R tags_b + p."""
    w = np.ones(len(q)) if w is None else w
    wn = w / w.sum()
    mt, mq = wn @ tags_b, wn @ q
    U, _, Vt = np.linalg.svd(((q - mq) * wn[:, None]).T @ (tags_b - mt))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    return R, mq - R @ mt


def linear_init(
    ranges,
    mask,
    anchors,
    tags_b,
    planar,
    height,
    side=-1.0,
    plane=None,
    system=None,
    rotation=True,
):
    """The initial pose [7] of `solve_poses` (`nrio.lsq.uls._initial_state`) for one frame
    (``plane``: `anchor_plane` of the anchors, computed when not given; ``system``: the
    `_LinearTags` of these anchors and tags, built when not given; ``rotation`` False: the
    tags cannot fix it, identity)."""
    centroid = anchors.mean(0)
    if plane is None and not planar:
        plane = anchor_plane(anchors)
    if system is None:
        system = _LinearTags.of(anchors, tags_b, planar, height, plane)
    if planar:
        q, usable, _ = system(ranges, mask)
        w = usable.astype(np.float64)
        n = float(w.sum())
        if n == 0:
            return np.array([*centroid[:2], height, 0.0, 0.0, 0.0, 1.0])
        # 2-D weighted Kabsch on complex numbers: q ~ e^(i yaw) t + xy
        zq, zt = q[:, 0] + 1j * q[:, 1], tags_b[:, 0] + 1j * tags_b[:, 1]
        mq, mt = (w @ zq) / n, (w @ zt) / n
        yaw = float(np.angle(w @ (np.conj(zt - mt) * (zq - mq)))) if n >= 2 and rotation else 0.0
        xy = mq - np.exp(1j * yaw) * mt
        xy = (xy.real, xy.imag)
        return np.array([xy[0], xy[1], height, 0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
    center, R_f, _, flat = plane
    q_f, usable, s2 = system(ranges, mask)  # in the anchors' principal frame
    if flat:
        h = side * np.sqrt(np.maximum(s2 - (q_f[:, :2] ** 2).sum(-1), 0.0))
        q_f = np.concatenate([q_f[:, :2], h[:, None]], axis=1)
    q = q_f @ R_f.T + center
    w = usable.astype(np.float64)
    n = w.sum()
    R = np.eye(3)
    if n >= 3 and rotation:
        R, p = rigid_fit(tags_b, q, w)
    elif n > 0:  # rotation unknown: identity, the body on the tags
        p = (w @ q) / n - R @ (w @ tags_b) / n
    else:
        p = centroid
    return np.concatenate([p, _matrix_to_quat(R)])
