"""The one LightningModule of nrio: any variant's model, the combined loss, optimizer, logging."""

from __future__ import annotations

import functools
import math
import os
import shutil
from collections.abc import Callable

import lightning as L
import numpy as np
import roma
import torch
from torch import Tensor

from nrio.models.fusion import RangingOdometry
from nrio.training.checkpoint_io import CHECKPOINT_KEY
from nrio.training.guards import NonFiniteGuard
from nrio.training.losses import CombinedLoss

CXX_COMPILERS = ("c++", "g++", "clang++")


def check_compile_backend(backend: str) -> None:
    """A ValueError, before any training, where ``module.compile`` cannot run ``backend``:
    an unknown backend, or ``inductor`` without a C++ compiler (``$CXX`` or one of
    `CXX_COMPILERS` on the PATH), which it would otherwise report at the first batch."""
    known = torch._dynamo.list_backends(exclude_tags=())
    if backend not in known:
        raise ValueError(f"unknown torch.compile backend {backend!r}; one of {sorted(known)}")
    if backend == "inductor":
        cxx = os.environ.get("CXX")
        if not (cxx and shutil.which(cxx)) and not any(map(shutil.which, CXX_COMPILERS)):
            raise ValueError(
                "the inductor backend generates C++ and no C++ compiler was found ($CXX, "
                f"{', '.join(CXX_COMPILERS)}): install one, set module.compile=false, or "
                "module.compile_backend=aot_eager (traced, not faster)"
            )


class NRIOModule(L.LightningModule):
    """Trains a `RangingOdometry` variant on windows unrolled like at test time.

    Args:
        model: the variant (UG, ULSG, ...), assembled from config.
        loss: the combined loss.
        optimizer: partial of a torch optimizer (params -> optimizer).
        scheduler: optional partial of a LR scheduler (optimizer -> scheduler), stepped per epoch.
        augment: callables applied to training batches.
        init_pos_sigma: std (m) of the noise on the ground-truth start pose of a training window.
        init_yaw_sigma_deg: std (degrees) of the yaw noise on that start pose.
        init_tilt_sigma_deg: std (degrees) of roll and pitch noise on that start pose (6-DoF
            sequences only).
        init_uls_prob: probability that a training window starts from its ULS pose instead.
        init_vel_sigma: std (m/s) of the noise on the ground-truth start velocity of a training
            window (IR variants; validation windows start at rest, like an online run).
        tbptt: truncated back-propagation length (steps; None = the whole window).
        compile: run the training windows' steps through one `torch.compile`d
            `RangingOdometry.step`, in the ``padded`` graph layout over the anchors each window
            measures (`RangingOdometry.compact_anchors`); not bitwise the same run as without.
            Validation and the online passes run eagerly (docs/training.md, Compiling).
        compile_backend: `torch.compile`'s backend (``inductor``: generated C++ kernels, needs
            a C++ compiler; ``aot_eager``: traced, no code generation, for tests).
        config: what a checkpoint must carry to rebuild the model without the run's config
            (``model``: the resolved model config, ``prior_uls``: the ULS prior's options);
            saved under ``checkpoint["nrio"]`` and read by `nrio.localizer.load_model`.
    """

    def __init__(
        self,
        model: RangingOdometry,
        loss: CombinedLoss,
        optimizer: Callable,
        scheduler: Callable | None = None,
        augment: list[Callable] | None = None,
        init_pos_sigma: float = 0.05,
        init_yaw_sigma_deg: float = 3.0,
        init_tilt_sigma_deg: float = 0.0,
        init_uls_prob: float = 0.3,
        init_vel_sigma: float = 0.1,
        tbptt: int | None = None,
        compile: bool = False,
        compile_backend: str = "inductor",
        config: dict | None = None,
    ):
        super().__init__()
        self.model = model
        self.loss = loss
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.augment = list(augment or [])
        self.init_pos_sigma = init_pos_sigma
        self.init_yaw_sigma = math.radians(init_yaw_sigma_deg)
        self.init_tilt_sigma = math.radians(init_tilt_sigma_deg)
        self.init_uls_prob = init_uls_prob
        self.init_vel_sigma = init_vel_sigma
        self.tbptt = tbptt
        self.compile = bool(compile)
        self.compile_backend = str(compile_backend)
        self._compiled_step = None  # built on the first training batch (`training_step_fn`)
        self.config = dict(config or {})
        self.nonfinite_guard = NonFiniteGuard(max_consecutive=3)
        self._val_sq: list[Tensor] = []
        self._val_sq_xyz: list[Tensor] = []
        self._val_plot: dict[str, np.ndarray] | None = None

    # ---------------------------------------------------------------- start of a window
    def initial_state(self, batch: dict[str, Tensor], train: bool) -> dict[str, Tensor]:
        """The state a window starts from. IR variants: a start from ULS has its roll and pitch
        levelled with the first step's accelerometer (as an online run does); training windows
        start with a noisy ground-truth velocity, validation windows with the true one (a
        validation window is a piece of an online run, whose velocity the run would know)."""
        p0, R0, from_uls = self.initial_pose(batch, train)
        # the start's std: ULS's (as online) or the noise drawn here (learned gain, height prior)
        noisy = torch.full_like(p0[:, 0], max(self.init_pos_sigma, 1e-3))
        kw = dict(pos_sigma=torch.where(from_uls, self.model.start_pos_sigma, noisy))
        if self.model.uses_imu:
            v0 = batch["gt_v_w"][:, 0]
            if train:
                v0 = v0 + torch.randn_like(v0) * self.init_vel_sigma
            kw.update(v_w=v0, imu=batch["imu"][:, 0], imu_mask=batch["imu_mask"][:, 0])
        return self.model.initial_state(p0, R0, level=from_uls, n_rot=batch["n_rot"][:, 0], **kw)

    def initial_pose(self, batch: dict[str, Tensor], train: bool) -> tuple[Tensor, Tensor, Tensor]:
        """Start pose (p [B,3], R [B,3,3]) of each window and whether it is the ULS one [B]."""
        p0, R0 = batch["gt_p_w"][:, 0], batch["gt_R_w"][:, 0]
        from_uls = batch["uls_valid"][:, 0]  # as at test time: from ULS where it has a solution
        if train:  # a noisy truth, or the ULS pose in a share of the windows
            B = p0.shape[0]
            planar = batch["planar"]
            noise_p = torch.randn_like(p0) * self.init_pos_sigma
            noise_p[:, 2] = torch.where(planar, torch.zeros_like(noise_p[:, 2]), noise_p[:, 2])
            rotvec = torch.randn(B, 3, dtype=p0.dtype, device=p0.device)
            tilt = torch.where(planar, 0.0, self.init_tilt_sigma)[:, None]
            yaw = torch.full_like(tilt, self.init_yaw_sigma)
            rotvec = rotvec * torch.cat([tilt, tilt, yaw], -1)
            p0, R0 = p0 + noise_p, roma.rotvec_to_rotmat(rotvec) @ R0
            from_uls = from_uls & (torch.rand(B, device=p0.device) < self.init_uls_prob)
        p_uls, R_uls = batch["uls_pos_w"][:, 0], batch["uls_R_w"][:, 0]
        return (
            torch.where(from_uls[:, None], p_uls, p0),
            torch.where(from_uls[:, None, None], R_uls, R0),
            from_uls,
        )

    def augmented(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The training augmentations applied to ``batch`` (the ULS prior keeps the values
        solved from the full ranges)."""
        for aug in self.augment:
            batch = aug(batch)
        return batch

    def training_step_fn(self):
        """What runs one step of a training window: None (the model's `step`) or, with
        ``compile``, that step compiled, in the ``padded`` graph layout."""
        if not self.compile:
            return None
        if self._compiled_step is None:
            step = functools.partial(self.model.step, layout="padded")
            self._compiled_step = torch.compile(step, backend=self.compile_backend, dynamic=False)
        return self._compiled_step

    def _forward_loss(self, batch: dict[str, Tensor], train: bool):
        state = self.initial_state(batch, train)
        if train and self.compile:  # the anchors each window measures (the padded layout)
            batch = self.model.compact_anchors(batch)
        if train:
            out = self.model.rollout(batch, state, self.tbptt, step=self.training_step_fn())
        else:
            out = self.model.rollout(batch, state)
        # The rotation is trained where the tags fix it or an IMU integrates it.
        rot_valid = None if self.model.uses_imu else batch.get("rot_observed")
        frame = self.model.frames(batch["n_center"], batch["n_rot"])  # L_abs's frame
        losses = self.loss(out, batch["gt_p_w"], batch["gt_R_w"], *frame, rot_valid=rot_valid)
        return out, losses

    # ------------------------------------------------------------------------ steps
    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        batch = self.augmented(batch)
        _, losses = self._forward_loss(batch, train=True)
        if not self.nonfinite_guard.check(losses["loss"], self.global_step):
            return None  # skipped (no backward, no optimiser step); aborts after a few in a row
        B = batch["ranges"].shape[0]
        for k, v in losses.items():
            self.log(
                f"train/{k}", v, prog_bar=k == "loss", batch_size=B, on_step=True, on_epoch=True
            )
        return losses["loss"]

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        out, losses = self._forward_loss(batch, train=False)
        B = batch["ranges"].shape[0]
        for k, v in losses.items():
            self.log(f"val/{k}", v, batch_size=B, on_epoch=True)
        d = out["p_w"] - batch["gt_p_w"]
        self._val_sq.append((d[..., :2] ** 2).sum(-1).flatten().detach().cpu())
        self._val_sq_xyz.append((d**2).sum(-1).flatten().detach().cpu())
        if batch_idx == 0:
            self._val_plot = {
                "est": out["p_w"][0].detach().cpu().numpy(),
                "gt": batch["gt_p_w"][0].cpu().numpy(),
                "uls": batch["uls_pos_w"][0].cpu().numpy(),
            }

    def on_validation_epoch_end(self) -> None:
        if not self._val_sq:
            return
        sq = torch.cat(self._val_sq)
        sq_xyz = torch.cat(self._val_sq_xyz)
        self.log("val/ape_xy_rmse", sq.mean().sqrt())
        self.log("val/ape_xyz_rmse", sq_xyz.mean().sqrt())
        self._val_sq.clear()
        self._val_sq_xyz.clear()
        self._log_figure()

    def _log_figure(self) -> None:
        exp = getattr(self.logger, "experiment", None)
        if self._val_plot is None or not hasattr(exp, "add_figure"):
            return
        from matplotlib.figure import Figure  # no pyplot: no global backend or figure list

        fig = Figure(figsize=(5, 5))
        ax = fig.subplots()
        for key, style in (("gt", "k-"), ("uls", "b."), ("est", "g-")):
            xy = self._val_plot[key]
            ax.plot(xy[:, 0], xy[:, 1], style, label=key, ms=2)
        ax.set(aspect="equal", xlabel="x [m]", ylabel="y [m]")
        ax.set_title(f"first validation window, epoch {self.current_epoch}")
        ax.legend()
        exp.add_figure("val/trajectory", fig, global_step=self.global_step)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint[CHECKPOINT_KEY] = {"version": 1, **self.config}

    def parameter_groups(self) -> list[dict]:
        """The optimizer's parameter groups: every parameter, and with the learned gain its
        process noise apart, without weight decay (three scalars that set the filter's time
        constant, not weights to shrink)."""
        if not self.model.learned_gain:
            return [{"params": list(self.parameters())}]
        noise = self.model.process_noise_raw
        rest = [p for p in self.parameters() if p is not noise]
        return [{"params": rest}, {"params": [noise], "weight_decay": 0.0}]

    def configure_optimizers(self):
        opt = self.optimizer_factory(params=self.parameter_groups())
        if self.scheduler_factory is None:
            return opt
        return {
            "optimizer": opt,
            "lr_scheduler": {
                "scheduler": self.scheduler_factory(optimizer=opt),
                "interval": "epoch",
            },
        }
