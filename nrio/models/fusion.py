"""The recurrent ranging(-inertial) odometry model: one step = prior -> graph -> update.

Variants are compositions of the same parts (chosen by config, never by subclassing):
- UG: the graph network alone; its prior is its own previous estimate.
- ULSG: UG whose body node also carries the least-squares (ULS) x, y in N.
- IR-UG / IR-ULSG: an IMU network (`nrio.models.inertial.InertialNet`) predicts the pose delta
  since the previous step; the prior is the previous estimate (+) that delta and the inertial
  features join the body node.

The boundary is a filter's: `nrio.models.filter.PoseFilter` owns the state and predicts the
prior; `nrio.models.measurement.GraphMeasurement` turns the prior and the step's ranges into a
pose correction (and its variance); the filter's update applies it. Per step k everything the
graph sees is in that step's nominal frame N_k (`frame="nominal"`, the paper's; ``"world"``:
N = W, the paper's Sec. IV-D ablation). Steps without any range keep their prior.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

import torch
from torch import Tensor, nn

from nrio.models.filter import PoseFilter, State
from nrio.models.measurement import GraphMeasurement

STEP_INPUTS = ("n_center", "n_rot", "ranges", "mask", "uls_pos_w", "uls_valid", "uls_R_w")
IMU_INPUTS = ("imu", "imu_dt", "imu_mask", "step_dt")
STATIC_INPUTS = ("anchors_w", "tags_b", "tag_valid", "planar", "height")
FRAMES = ("nominal", "world")
# The keyword options of the two parts, which a model config gives flat (model.<option>).
FILTER_OPTIONS = tuple(inspect.signature(PoseFilter).parameters)[1:]
GRAPH_OPTIONS = tuple(inspect.signature(GraphMeasurement).parameters)[3:]


class RangingOdometry(nn.Module):
    """A variant: a `PoseFilter` around a `GraphMeasurement`.

    Args:
        graph_net: a callable (anchor_dim, tag_dim, body_dim[, out_dim]) -> nn.Module (a Hydra
            partial of `nrio.models.uwb_gat.UWBGraphNet`).
        name: the variant's name (ug, ulsg, ir_ug, ir_ulsg), used for metric keys.
        inertial: optional IMU network (an `InertialNet`, or a callable returning one): IR-UG
            and IR-ULSG. Every sequence then needs IMU data.
        frame: ``nominal`` (the paper's) or ``world``: the frame the graph's inputs and outputs
            and the absolute loss are in.
        **options: those of `PoseFilter` (the state's update rules: ``correction_gain``,
            ``rotation_correction``, ``start_height_prior``, ...) and of `GraphMeasurement`
            (what the graph reads: ``use_ls``, ``prior_residual``, ``prior_gn_step``,
            ``length_scale``, ``graph_layout``, ...), documented there.
    """

    def __init__(
        self,
        graph_net: Callable[..., nn.Module],
        name: str = "ug",
        inertial: nn.Module | Callable[[], nn.Module] | None = None,
        frame: str = "nominal",
        **options,
    ):
        super().__init__()
        unknown = sorted(set(options) - set(FILTER_OPTIONS) - set(GRAPH_OPTIONS))
        if unknown:
            raise TypeError(f"model {name}: unknown option(s) {unknown}")
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, not {frame!r}")
        self.name, self.frame = name, frame
        try:
            self.filter = PoseFilter(
                inertial, **{k: v for k, v in options.items() if k in FILTER_OPTIONS}
            )
        except ValueError as e:
            raise ValueError(f"model {name}: {e}") from None
        self.measurement = GraphMeasurement(
            graph_net,
            feat_dim=self.filter.feat_dim,
            with_variance=self.filter.learned_gain,
            **{k: v for k, v in options.items() if k in GRAPH_OPTIONS},
        )

    @property
    def uses_imu(self) -> bool:
        return self.filter.uses_imu

    @property
    def use_ls(self) -> bool:
        """Whether the graph reads the ULS pose at every step (ULSG, IR-ULSG)."""
        return self.measurement.use_ls

    @property
    def learned_gain(self) -> bool:
        return self.filter.learned_gain

    @property
    def rotation_correction(self) -> str:
        """What corrects the prior's orientation (`PoseFilter`); may be set on a trained model."""
        return self.filter.rotation_correction

    @rotation_correction.setter
    def rotation_correction(self, value: str) -> None:
        try:
            self.filter.rotation_correction = value
        except ValueError as e:
            raise ValueError(f"model {self.name}: {e}") from None

    @property
    def step_inputs(self) -> tuple[str, ...]:
        """The per-step tensors `step` reads (besides the static ones)."""
        return STEP_INPUTS + (IMU_INPUTS if self.uses_imu else ())

    def frames(self, n_center: Tensor, n_rot: Tensor) -> tuple[Tensor, Tensor]:
        """The frame the graph works in, from the steps' nominal frames (any leading shape):
        those, or W (``frame="world"``)."""
        if self.frame == "nominal":
            return n_center, n_rot
        eye = torch.eye(3, dtype=n_rot.dtype, device=n_rot.device)
        return torch.zeros_like(n_center), eye.expand_as(n_rot)

    def initial_state(
        self, p_w: Tensor, R_w: Tensor, *args, n_rot: Tensor | None = None, **kw
    ) -> State:
        """The state before the first step (`PoseFilter.initial_state`, ``n_rot`` the first
        step's nominal frame)."""
        if self.frame == "world":  # P's axes are W's
            n_rot = None
        return self.filter.initial_state(p_w, R_w, *args, n_rot=n_rot, **kw)

    def step(
        self, state: State, x: dict[str, Tensor], layout: str | None = None
    ) -> tuple[State, dict[str, Tensor]]:
        """One time step for a batch of B items: prior -> graph -> update.

        Args:
            state: the recurrent state (`PoseFilter`): the previous estimate in W.
            x: step inputs: ``anchors_w`` [B,A,3], ``tags_b`` [B,M,3], ``tag_valid`` [B,M],
                ``n_center`` [B,3], ``n_rot`` [B,3,3], ``ranges``/``mask`` [B,M,A],
                ``uls_pos_w`` [B,3], ``uls_R_w`` [B,3,3], ``uls_valid`` [B], ``planar`` [B],
                ``height`` [B]; for the IR variants ``imu`` [B,S,6], ``imu_dt``/``imu_mask``
                [B,S], ``step_dt`` [B].
            layout: the graph layout of this step (default ``graph_layout``); ``padded`` for a
                step under `torch.compile`.

        Returns:
            the new state and the outputs ``p_w`` [B,3], ``R_w`` [B,3,3] (the estimate in W),
            ``p_n``, ``R_n`` (in N), and ``delta_w`` [B,3] (the IMU network's position delta,
            IR variants), ``gain`` [B,3] (the learned gain).
        """
        # Unmeasured entries may hold anything (NaN included): they must never reach a network.
        x = dict(x, ranges=torch.where(x["mask"], x["ranges"], torch.zeros_like(x["ranges"])))
        frame = self.frames(x["n_center"], x["n_rot"])
        prior = self.filter.predict(state, x, frame)
        meas = self.measurement(x, prior.p_n, prior.R_n, frame, prior.feats, prior.var, layout)
        return self.filter.update(state, prior, meas, x, frame)

    # ---------------------------------------------------------------------------- rollout
    def rollout(
        self,
        batch: dict[str, Tensor],
        state: State,
        tbptt: int | None = None,
        step: Callable[[State, dict[str, Tensor]], tuple[State, dict[str, Tensor]]] | None = None,
    ) -> dict[str, Tensor]:
        """Run K steps of a batch of windows, each step's estimate being the next prior.

        Args:
            batch: per-step tensors [B, K, ...] (see `step`) and per-window ones [B, ...]
                (``anchors_w``, ``tags_b``, ``tag_valid``, ``planar``, ``height``).
            state: the state before the first step (`initial_state`).
            tbptt: detach the recurrent state every ``tbptt`` steps (None: full BPTT).
            step: what runs one step (default `step`; the training module passes its
                compiled step, ``module.compile``).

        Returns:
            every output of `step` stacked over steps: ``p_w`` [B,K,3], ``R_w`` [B,K,3,3],
            ``p_n``, ``R_n`` (and ``delta_w`` [B,K,3] for the IR variants).
        """
        self.check_inputs(batch)
        K = batch["ranges"].shape[1]
        static = {k: batch[k] for k in STATIC_INPUTS}
        outs: dict[str, list[Tensor]] = {}
        step = step or self.step
        for k in range(K):
            if tbptt and k and k % tbptt == 0:
                state = {key: v.detach() for key, v in state.items()}
            x = dict(static)
            for key in self.step_inputs:
                x[key] = batch[key][:, k]
            state, out = step(state, x)
            for key, v in out.items():
                outs.setdefault(key, []).append(v)
        return {k: torch.stack(v, dim=1) for k, v in outs.items()}

    @staticmethod
    def compact_anchors(batch: dict[str, Tensor], multiple: int = 4) -> dict[str, Tensor]:
        """``batch`` with its anchor axis cut to the anchors each window measures.

        Per window the anchors some range of the window measures come first (in their order),
        the rest after; the axis keeps the most any window measures, rounded up to
        ``multiple`` (so that a compiled step meets few shapes), never more than it had. A
        window's steps, and so its estimates, do not change: an anchor no range measures
        reaches no output (every layout masks it). A batch of tunnel windows measures at most
        10 of its 36 anchors per window: the ``padded`` layout of a compiled step would
        otherwise compute all 36.
        """
        seen = batch["mask"].flatten(1, 2).any(1)  # [B,A]: measured in some step, by some tag
        A = seen.shape[1]
        most = int(seen.sum(1).max()) if seen.numel() else 0
        width = min(A, max(multiple, -(-most // multiple) * multiple))
        if width >= A:
            return batch
        order = torch.argsort((~seen).to(torch.uint8), dim=1, stable=True)[:, :width]  # [B,W]
        out = dict(batch)
        out["anchors_w"] = batch["anchors_w"].gather(1, order[..., None].expand(-1, -1, 3))
        K, M = batch["mask"].shape[1:3]
        idx = order[:, None, None].expand(-1, K, M, -1)
        out["ranges"] = batch["ranges"].gather(3, idx)
        out["mask"] = batch["mask"].gather(3, idx)
        return out

    def check_inputs(self, inputs: dict[str, Tensor], where: str = "the batch") -> None:
        """A clear error when an IR variant meets data without an IMU."""
        missing = [k for k in self.step_inputs if k not in inputs]
        if missing:
            hint = " (this variant needs IMU data)" if "imu" in missing else ""
            raise ValueError(f"model {self.name}: {where} lacks {missing}{hint}")
