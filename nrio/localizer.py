"""On-robot use: a trained model as a streaming localizer, one UWB step at a time.

```python
from nrio.localizer import Localizer
loc = Localizer.from_checkpoint("outputs/train/.../checkpoints/best.ckpt", anchors_w, tags_b)
for t, ranges, imu_t, imu in stream:          # ranges [M, A] (NaN or mask for missing)
    pose = loc.step(t, ranges, imu_t=imu_t, imu=imu)   # [7]: x y z qx qy qz qw in W
```
Per step it does what the offline pipeline does for a whole sequence (`prepare_sequence` +
`run_online`): the nominal frame from the anchors in range, the ULS prior of that frame
(`nrio.lsq.uls.FrameSolver.solve_uls`), the IMU samples since the previous step, then
`nrio.training.online.online_step`, the step the offline pass runs too. The same inputs give
the same poses as `run_online` (tested). A run starts at the first step after the first one
whose ULS pose is valid; until then `step` returns the ULS pose and `valid` is False.

Asynchronous ranges (a radio that ranges one anchor at a time): with ``resample_hz`` (taken
from the checkpoint of a model trained with ``data.resample_hz``) feed each range, or any
ranges that share a timestamp, to ``add`` as they arrive; it assembles steps at that rate the
way the offline pipeline does (`nrio.data.steps`) and returns the pose of every step completed::

    for t, ranges, mask, imu_t, imu in stream:     # in time order; either part may be empty
        for t_step, pose in loc.add(t, ranges, mask, imu_t=imu_t, imu=imu):
            ...
    for t_step, pose in loc.flush(): ...           # the steps up to the last input
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from hydra.utils import instantiate

from nrio.data.sequence import Meta
from nrio.data.steps import RangeHold
from nrio.data.steps import check_options as check_step_options
from nrio.geometry.nominal import NominalFrameTracker
from nrio.lsq.bias import PairBias
from nrio.lsq.core import STATUS_OK, matrix_to_quat, quat_to_matrix
from nrio.lsq.uls import FrameSolver
from nrio.models.fusion import RangingOdometry
from nrio.training.checkpoint_io import CHECKPOINT_KEY
from nrio.training.online import online_step
from nrio.training.prepare import imu_sample_weights

PRETRAINED = "pretrained:"  # ckpt=pretrained:NAME, a checkpoint of nrio/resources/pretrained
PRETRAINED_DIR = Path(__file__).resolve().parent / "resources" / "pretrained"


def pretrained_names() -> list[str]:
    """The checkpoints shipped with the package (``pretrained:<name>``)."""
    return sorted(p.stem for p in PRETRAINED_DIR.glob("*.ckpt"))


def checkpoint_path(ckpt: str | Path) -> Path:
    """The file of ``ckpt``: a path, or ``pretrained:<name>`` for a shipped checkpoint."""
    text = str(ckpt)
    if not text.startswith(PRETRAINED):
        return Path(ckpt)
    name = text[len(PRETRAINED) :]
    if name not in pretrained_names():
        raise ValueError(f"no pretrained checkpoint {name!r}; shipped: {pretrained_names()}")
    return PRETRAINED_DIR / f"{name}.ckpt"


def load_model(path: str | Path) -> tuple[RangingOdometry, dict]:
    """The trained model of a checkpoint written by ``nrio-train`` (a path, or
    ``pretrained:<name>``) and its saved config."""
    from nrio.training.checkpoint_io import CorruptCheckpointError, load_checkpoint

    path = checkpoint_path(path)
    try:  # as data: a checkpoint that could run code is refused; a missing one is not found
        ckpt = load_checkpoint(path)
    except CorruptCheckpointError as e:  # truncated, not a checkpoint, or unsafe
        raise ValueError(f"checkpoint {path} cannot be read: {e}") from e
    info = ckpt.get(CHECKPOINT_KEY)  # load_checkpoint returns dicts alone
    if not info or "model" not in info:
        raise ValueError(
            f"checkpoint {path} has no '{CHECKPOINT_KEY}' entry with the model config "
            "(was it written by nrio-train?)"
        )
    model = instantiate(info["model"])
    prefix = "model."  # the NRIOModule's state dict: the model's weights under its attribute
    state = {k[len(prefix) :]: v for k, v in ckpt["state_dict"].items() if k.startswith(prefix)}
    model.load_state_dict(state)
    return model.eval(), info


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
        max_imu_gap: integration weight cap of one IMU sample (as `imu_per_step`).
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
        max_imu_gap: float = 0.1,
        range_bias: np.ndarray | None = None,
        resample_hz: float | None = None,
        resample_max_age_s: float = 0.25,
    ):
        self.model = model.eval()
        self.anchors_w = np.asarray(anchors_w, dtype=np.float64)
        self.tags_b = np.asarray(tags_b, dtype=np.float64)
        self.planar, self.height = bool(planar), height
        self.shape = shape = (len(self.tags_b), len(self.anchors_w))  # of a step's ranges
        self.range_bias = None if range_bias is None else np.asarray(range_bias, np.float64)
        if self.range_bias is not None and self.range_bias.shape != shape:
            raise ValueError(
                f"range_bias must be [tags, anchors] = {shape}, got {self.range_bias.shape}"
            )
        self.uls = dict(uls or {})
        if self.uls.get("side") is None:
            self.uls["side"] = Meta(body_side=body_side).side
        self.max_imu_gap = max_imu_gap
        self.dtype = next(model.parameters()).dtype  # of every input (cast in numpy)
        self._np_dtype = torch.empty(0, dtype=self.dtype).numpy().dtype
        self._static = self._batch(
            anchors_w=self.anchors_w, tags_b=self.tags_b, height=height or 0.0
        )
        self._static.update(
            tag_valid=torch.ones(1, len(self.tags_b), dtype=torch.bool),
            planar=torch.tensor([self.planar]),
        )
        kw = {k: v for k, v in self.uls.items() if k != "dtype"}  # dtype: of solve_poses' outputs
        if kw.pop("init", None) is not None:
            raise ValueError("the Localizer's ULS starts from its linear initialisation")
        self._uls = FrameSolver(
            self.anchors_w, self.tags_b, planar=self.planar, height=height, **kw
        )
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
        path = checkpoint_path(path)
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

    @classmethod
    def from_pretrained(cls, name: str, anchors_w, tags_b, **kw) -> Localizer:
        """A checkpoint shipped with the package (`pretrained_names`: ``indoor_ug``,
        ``indoor_ulsg``, trained on the indoor dataset) as a Localizer; as `from_checkpoint`."""
        return cls.from_checkpoint(f"{PRETRAINED}{name}", anchors_w, tags_b, **kw)

    def reset(self) -> None:
        """Forget the past: the next step starts again from ULS."""
        self.state = None
        self.valid = False
        self._t_prev: float | None = None
        self._imu_t_prev: float | None = None
        self._tracker = NominalFrameTracker(self.anchors_w)
        self._hold = RangeHold(*self.shape, self.resample_max_age_s)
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
        if ranges.shape != self.shape or mask.shape != self.shape:
            raise ValueError(f"ranges and mask must be [tags, anchors] = {self.shape}")
        if self.range_bias is not None:
            ranges = ranges - self.range_bias
        ranges = np.where(mask, ranges, 0.0)
        c, Rn = self._tracker.update(mask.any(axis=0))
        if self.state is not None and not self.model.use_ls:
            # UG / IR-UG read the ULS pose only to start from: no solve once running.
            uls_pose, uls_ok = np.r_[0.0, 0, 0, 0, 0, 0, 1], False
        else:
            uls_pose, status, _, _ = self._uls.solve_uls(ranges, mask)
            uls_ok = status == STATUS_OK
        x = dict(self._static, mask=torch.from_numpy(mask[None]), uls_valid=torch.tensor([uls_ok]))
        x.update(
            self._batch(
                n_center=c,
                n_rot=Rn,
                ranges=ranges,
                uls_pos_w=uls_pose[:3],
                uls_R_w=quat_to_matrix(uls_pose[3:]),
            )
        )
        first = self._t_prev is None  # a step without a previous one: no interval to run
        dt = 0.0 if first else float(t) - self._t_prev
        if self.model.uses_imu:
            x.update(self._imu_inputs(imu_t, imu, dt))
        self._t_prev = float(t)
        can_start = uls_ok and not first
        if not (self.valid or can_start):  # nothing to start from yet
            return uls_pose
        started, can_start = torch.tensor([self.valid]), torch.tensor([can_start])
        self.state, now, (p, R) = online_step(self.model, self.state, started, x, can_start)
        self.valid = bool(now[0])
        p, R = p.numpy()[0].astype(np.float64), R.numpy()[0].astype(np.float64)
        pose = np.concatenate([p, matrix_to_quat(R)])
        if not np.isfinite(pose).all():
            raise FloatingPointError(f"{self.model.name}: non-finite pose at t={t}")
        return pose

    def _imu_inputs(self, imu_t, imu, dt: float) -> dict[str, torch.Tensor]:
        if imu is None or imu_t is None or len(imu_t) == 0:  # no sample: a masked empty slot
            samples, weights, mask = np.zeros((1, 6)), np.zeros(1), np.zeros(1, dtype=bool)
        else:
            imu_t = np.asarray(imu_t, dtype=np.float64).reshape(-1)
            samples = np.asarray(imu, dtype=np.float64).reshape(len(imu_t), 6)
            weights = imu_sample_weights(imu_t, self._imu_t_prev, self.max_imu_gap)
            mask = np.ones(len(imu_t), dtype=bool)
            self._imu_t_prev = float(imu_t[-1])
        out = self._batch(imu=samples, imu_dt=weights, step_dt=dt)
        return dict(out, imu_mask=torch.from_numpy(mask[None]))

    def _batch(self, **arrays) -> dict[str, torch.Tensor]:
        """Arrays as the model's inputs: a batch of one, in the model's dtype (cast in numpy)."""
        return {k: torch.from_numpy(np.asarray(v, self._np_dtype)[None]) for k, v in arrays.items()}
