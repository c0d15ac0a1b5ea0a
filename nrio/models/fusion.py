"""The recurrent ranging(-inertial) odometry model: a filter around the graph network.

Variants are configs of the same parts, never subclasses: UG (the graph network alone; its
prior is its own previous estimate), ULSG (UG whose body node also reads the ULS pose), IR-UG
and IR-ULSG (an IMU network, `nrio.models.inertial.InertialNet`, predicts the pose delta since
the previous step: the prior is the previous estimate (+) that delta, and its features join the
body node).

The boundary is TLIO's (Liu et al., 2020): `RangingOdometry` is the filter, which owns the
recurrent state (the pose ``p`` [B,3], ``R`` [B,3,3] in W; IMU variants: the velocity ``v`` and
accelerometer bias ``b`` [B,3] in W and the IMU network's GRU state ``h``; the learned gain: the
prior position's variance ``P`` [B,3] per axis of N) and its update rules. Each `step` predicts
the prior, has `nrio.models.measurement.GraphMeasurement` turn the prior and the step's ranges
into a pose correction (and its variance), and updates the state with it (`update`). Per step
k the graph works in that step's nominal frame N_k (``frame="nominal"``, the paper's;
``"world"``: N = W, the paper's Sec. IV-D ablation). Steps without any range keep their prior.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor, nn

from nrio.geometry.nominal import points_n_to_w, points_w_to_n, rotations_w_to_n
from nrio.geometry.rotations import level_with_gravity, rotvec_to_rotmat, yaw_of, yaw_rotmat
from nrio.models.measurement import GraphMeasurement, Measurement, huber_weights, range_residuals

STEP_INPUTS = ("n_center", "n_rot", "ranges", "mask", "uls_pos_w", "uls_valid", "uls_R_w")
IMU_INPUTS = ("imu", "imu_dt", "imu_mask", "step_dt")
STATIC_INPUTS = ("anchors_w", "tags_b", "tag_valid", "planar", "height")
FRAMES = ("nominal", "world")
ROTATION_CORRECTIONS = ("graph", "ranging")
CORRECTION_GAINS = ("full", "learned")
# What the graph reads: the options a model config gives flat (model.<option>) for the graph.
GRAPH_OPTIONS = tuple(inspect.signature(GraphMeasurement).parameters)[3:]
State = dict[str, Tensor]


class Prior(NamedTuple):
    """A step's prior pose, in W and in the step's frame N, and what the prediction leaves
    for the update."""

    p_w: Tensor  # [B,3]
    R_w: Tensor  # [B,3,3]
    p_n: Tensor  # [B,3]
    R_n: Tensor  # [B,3,3]
    var: Tensor | None  # [B,3] its variance per axis of N (learned gain), else None
    feats: list[Tensor]  # extra body-node features (the IMU network's)
    imu: dict[str, Tensor] | None  # the IMU network's outputs (IR variants)


def _logit(p: float) -> Tensor:
    p = min(max(float(p), 1e-4), 1 - 1e-4)
    return torch.tensor(math.log(p / (1 - p)))


class RangingOdometry(nn.Module):
    """A variant: the filter and its graph network.

    Args:
        graph_net: a callable (anchor_dim, tag_dim, body_dim[, out_dim]) -> nn.Module (a Hydra
            partial of `nrio.models.uwb_gat.UWBGraphNet`).
        name: the variant's name (ug, ulsg, ir_ug, ir_ulsg), used for metric keys.
        inertial: optional IMU network (an `InertialNet`, or a callable returning one): IR-UG
            and IR-ULSG. Every sequence then needs IMU data.
        frame: ``nominal`` (the paper's) or ``world``: the frame the graph's inputs and outputs
            and the absolute loss are in.
        correction_gain: ``full`` (the paper's): the estimate is the prior plus the graph's
            translation. ``learned`` (IMU variants): K = P / (P + S) per axis of N applies it, P
            the prior's variance (grown by a learned process noise per second, shrunk to
            (1 - K) P by each update, started at ``start_pos_sigma``^2), S the graph's variance
            of its translation.
        process_noise: initial process noise (m^2/s per axis; learned) of ``learned``.
        start_pos_sigma: std (m per axis) of the start position of an online run (its ULS pose).
        start_height_prior: fuse the start's height with the train flights' heights (their mean
            and std, `set_start_height`, carried in the checkpoint): the inverse-variance mean
            of the start's z and theirs, and with ``learned`` P's z starts at the fused variance.
        rotation_correction: ``graph`` (the paper's) applies the graph's rotation; ``ranging``
            (IMU variants) ignores it and turns the yaw by ``heading_gain`` of the Gauss-Newton
            yaw step of the range residuals at the new position through the tags' lever arms
            (Huber-weighted at ``heading_huber``, at most ``max_heading_step`` rad a step). It
            may be switched on a trained model.
        velocity_gain, bias_gain: initial gains (learned, per axis) of the velocity and
            accelerometer-bias corrections by the update's innovation (IMU variants).
        max_speed, max_accel_bias: bounds (m/s, m/s^2 per axis) on the carried velocity and bias.
        **graph_options: what the graph reads (`GraphMeasurement`: ``use_ls``,
            ``prior_residual``, ``prior_gn_step``, ``length_scale``, ``graph_layout``, ...).
    """

    def __init__(
        self,
        graph_net: Callable[..., nn.Module],
        name: str = "ug",
        inertial: nn.Module | Callable[[], nn.Module] | None = None,
        frame: str = "nominal",
        correction_gain: str = "full",
        process_noise: float = 0.1,
        start_pos_sigma: float = 1.0,
        start_height_prior: bool = False,
        rotation_correction: str = "graph",
        heading_gain: float = 0.05,
        heading_huber: float = 0.3,
        max_heading_step: float = 0.02,
        velocity_gain: float = 0.2,
        bias_gain: float = 0.02,
        max_speed: float = 20.0,
        max_accel_bias: float = 1.0,
        **graph_options,
    ):
        super().__init__()
        self.name, self.frame = name, frame
        unknown = sorted(set(graph_options) - set(GRAPH_OPTIONS))
        if unknown:
            raise TypeError(f"model {name}: unknown option(s) {unknown}")
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, not {frame!r}")
        if inertial is not None and not isinstance(inertial, nn.Module):
            inertial = inertial()
        self.inertial = inertial
        if correction_gain not in CORRECTION_GAINS:
            raise ValueError(
                f"model {name}: correction_gain must be one of {CORRECTION_GAINS}, "
                f"not {correction_gain!r}"
            )
        self.correction_gain = correction_gain
        if self.learned_gain and inertial is None:
            raise ValueError(
                f"model {name}: correction_gain='learned' needs an IMU variant (ir_ug, "
                "ir_ulsg): the prior's variance grows with the IMU steps' durations"
            )
        if not (process_noise > 0 and start_pos_sigma > 0):
            raise ValueError(
                f"model {name}: process_noise and start_pos_sigma must be > 0, not "
                f"{process_noise!r}, {start_pos_sigma!r}"
            )
        if not 0 < heading_gain <= 1:
            raise ValueError(f"model {name}: heading_gain must be in (0, 1], not {heading_gain!r}")
        self.start_pos_sigma = float(start_pos_sigma)
        self.start_height_prior = bool(start_height_prior)
        if self.start_height_prior:  # (mean, std) of the train flights' heights, in W (m)
            self.register_buffer("start_height", torch.full((2,), float("nan")))
        if self.learned_gain:  # softplus^-1 of the initial process noise, per axis
            q = torch.tensor(float(process_noise))
            self.process_noise_raw = nn.Parameter(
                (q + torch.log(-torch.expm1(-q))).expand(3).clone()
            )
        self.rotation_correction = rotation_correction
        self.heading_gain, self.heading_huber = float(heading_gain), float(heading_huber)
        self.max_heading_step = float(max_heading_step)
        self.max_speed, self.max_accel_bias = float(max_speed), float(max_accel_bias)
        if inertial is not None:
            self.velocity_gain_logit = nn.Parameter(_logit(velocity_gain).expand(3).clone())
            self.bias_gain_logit = nn.Parameter(_logit(bias_gain).expand(3).clone())
        self.measurement = GraphMeasurement(
            graph_net,
            feat_dim=inertial.feat_dim if inertial is not None else 0,
            with_variance=self.learned_gain,
            **graph_options,
        )

    # ------------------------------------------------------------------------ options
    @property
    def uses_imu(self) -> bool:
        return self.inertial is not None

    @property
    def use_ls(self) -> bool:
        """Whether the graph reads the ULS pose at every step (ULSG, IR-ULSG)."""
        return self.measurement.use_ls

    @property
    def learned_gain(self) -> bool:
        """Whether the graph's translation goes through the learned gain (``correction_gain``)."""
        return self.correction_gain == "learned"

    @property
    def rotation_correction(self) -> str:
        """``graph`` or ``ranging``: what corrects the prior's orientation."""
        return self._rotation_correction

    @rotation_correction.setter
    def rotation_correction(self, value: str) -> None:
        self.check_rotation_correction(value)
        self._rotation_correction = value

    def check_rotation_correction(self, value: str) -> None:
        """A ValueError unless this variant can take ``value`` as its rotation correction."""
        if value not in ROTATION_CORRECTIONS:
            raise ValueError(
                f"model {self.name}: rotation_correction must be one of {ROTATION_CORRECTIONS}, "
                f"not {value!r}"
            )
        if value == "ranging" and not self.uses_imu:
            raise ValueError(
                f"model {self.name}: rotation_correction='ranging' needs an IMU variant (ir_ug, "
                "ir_ulsg): without the IR's gyro the orientation has nothing to carry it"
            )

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

    # -------------------------------------------------------------------------- start
    def set_start_height(self, mean: float, std: float) -> None:
        """The height prior of ``start_height_prior`` (m, in W): the train flights' heights."""
        if not self.start_height_prior:
            raise ValueError("set_start_height needs start_height_prior=true")
        if not (math.isfinite(mean) and math.isfinite(std) and std > 0):
            raise ValueError(
                f"start height prior: mean {mean!r} and std {std!r} must be finite, the std > 0"
            )
        self.start_height.copy_(torch.tensor([float(mean), float(std)]))

    def initial_state(
        self,
        p_w: Tensor,
        R_w: Tensor,
        v_w: Tensor | None = None,
        *,
        imu: Tensor | None = None,
        imu_mask: Tensor | None = None,
        level: Tensor | None = None,
        pos_sigma: Tensor | None = None,
        n_rot: Tensor | None = None,
    ) -> State:
        """The state before the first step: a pose (and a velocity, default 0).

        IMU variants given the first step's samples (``imu`` [B,S,6], ``imu_mask`` [B,S]):
        roll and pitch are levelled with their mean specific force, only the yaw of ``R_w``
        kept (where ``level`` [B] is True; default everywhere). ``pos_sigma`` [B] (m; default
        ``start_pos_sigma``): the start position's std. ``n_rot`` [B,3,3]: the first step's
        frame N, the axes of P (default, and with ``frame="world"``: W's).
        """
        if self.uses_imu and imu is not None:
            m = imu_mask.to(imu.dtype)[..., None]
            levelled = level_with_gravity(R_w, (imu[..., :3] * m).sum(-2) / m.sum(-2).clamp_min(1))
            R_w = levelled if level is None else torch.where(level[:, None, None], levelled, R_w)
        if pos_sigma is None:
            pos_sigma = torch.full_like(p_w[:, 0], self.start_pos_sigma)
        pos_var = (pos_sigma.to(p_w.dtype) ** 2)[:, None].expand_as(p_w).clone()
        if self.start_height_prior:
            p_w, pos_var = self._with_height_prior(p_w, pos_var)
        state = {"p": p_w, "R": R_w}
        if self.uses_imu:
            state["v"] = torch.zeros_like(p_w) if v_w is None else v_w
            state["b"] = torch.zeros_like(p_w)
            state["h"] = self.inertial.initial_state(p_w.shape[0], p_w)
        if self.learned_gain:  # the diagonal of R^T diag(var_W) R: the variance per axis of N
            if n_rot is not None and self.frame == "nominal":
                pos_var = (n_rot.to(p_w.dtype) ** 2 * pos_var[..., None]).sum(-2)
            state["P"] = pos_var
        return state

    def _with_height_prior(self, p_w: Tensor, pos_var: Tensor) -> tuple[Tensor, Tensor]:
        """The start position and its variance [B,3], z fused with the height prior."""
        mean, std = (float(v) for v in self.start_height)
        if not (math.isfinite(mean) and math.isfinite(std)):
            raise ValueError(
                "start_height_prior is on but no height prior was set (set_start_height: "
                "nrio-train fits it on the train flights)"
            )
        w_start, w_prior = 1.0 / pos_var[:, 2], 1.0 / std**2
        z = (p_w[:, 2] * w_start + mean * w_prior) / (w_start + w_prior)
        p_w = torch.cat([p_w[:, :2], z[:, None]], -1)
        pos_var = torch.cat([pos_var[:, :2], (1.0 / (w_start + w_prior))[:, None]], -1)
        return p_w, pos_var

    # ------------------------------------------------------------------------- a step
    def step(
        self, state: State, x: dict[str, Tensor], layout: str | None = None
    ) -> tuple[State, dict[str, Tensor]]:
        """One time step for a batch of B items: prior -> graph -> update.

        Args:
            state: the recurrent state: the previous estimate in W.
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
        prior = self.predict(state, x, frame)
        meas = self.measurement(x, prior.p_n, prior.R_n, frame, prior.feats, prior.var, layout)
        return self.update(state, prior, meas, x, frame)

    def predict(self, state: State, x: dict[str, Tensor], frame: tuple[Tensor, Tensor]) -> Prior:
        """The step's prior: the previous estimate, moved by the IMU network's delta; in W and
        in the step's frame N (``frame``: center [B,3], axes [B,3,3])."""
        p_w, R_w = state["p"], state["R"]
        feats, imu = [], None
        if self.uses_imu:
            imu = self.inertial(
                x["imu"],
                x["imu_dt"],
                x["imu_mask"],
                R_w,
                state["v"],
                x["step_dt"],
                state["h"],
                state["b"],
            )
            p_w, R_w = p_w + imu["delta_p"], imu["delta_R"] @ R_w
            feats.append(imu["feat"])
        var = None
        if self.learned_gain:  # the prior's variance, grown over the step
            q = nn.functional.softplus(self.process_noise_raw)
            var = state["P"] + q * x["step_dt"].clamp_min(0)[:, None]
        c, Rn = frame
        p_n, R_n = points_w_to_n(p_w, c, Rn), rotations_w_to_n(R_w, Rn)
        return Prior(p_w, R_w, p_n, R_n, var, feats, imu)

    def update(
        self,
        state: State,
        prior: Prior,
        meas: Measurement,
        x: dict[str, Tensor],
        frame: tuple[Tensor, Tensor],
    ) -> tuple[State, dict[str, Tensor]]:
        """The new state from the prior and the step's measurement (in the step's frame N
        ``frame``: center [B,3], axes [B,3,3]), and the step's outputs (`step`): the translation
        applied whole or through the learned gain, the rotation the graph's or the ranging yaw
        step's, a planar body kept level at its height, the velocity and bias corrected like an
        alpha-beta-gamma filter's (`_velocity_and_bias`)."""
        c, Rn = frame
        has = meas.has_ranges
        outputs: dict[str, Tensor] = {}
        correction, P = meas.translation, prior.var
        if self.learned_gain:
            K = torch.where(has, P / (P + meas.variance), torch.zeros_like(P))
            correction, P = K * correction, (1 - K) * P
            outputs["gain"] = K
        p_n = prior.p_n + torch.where(has, correction, torch.zeros_like(prior.p_n))
        turn = has if self._rotation_correction == "graph" else torch.zeros_like(has)
        dR = rotvec_to_rotmat(torch.where(turn, meas.rotation, torch.zeros_like(p_n)))
        R_n = prior.R_n @ dR
        p_w, R_w = points_n_to_w(p_n, c, Rn), Rn @ R_n
        planar = x["planar"][:, None]  # a planar body stays level at its known height
        p_w = torch.where(planar, torch.cat([p_w[:, :2], x["height"][:, None]], dim=-1), p_w)
        if self._rotation_correction == "ranging":
            R_w = yaw_rotmat(self._ranging_yaw_step(x, p_w, R_w)) @ R_w
        R_w = torch.where(planar[..., None], yaw_rotmat(yaw_of(R_w)), R_w)
        new_state = {"p": p_w, "R": R_w}
        if self.uses_imu:
            new_state.update(self._velocity_and_bias(state, prior, p_w, x["step_dt"]))
            outputs["delta_w"] = prior.imu["delta_p"]
            if self.learned_gain:
                new_state["P"] = P
        outputs.update(
            p_w=p_w, R_w=R_w, p_n=points_w_to_n(p_w, c, Rn), R_n=rotations_w_to_n(R_w, Rn)
        )
        return new_state, outputs

    def _velocity_and_bias(self, state: State, prior: Prior, p_w: Tensor, step_dt: Tensor) -> State:
        """The velocity, bias and GRU states after the update: predicted with the IMU's
        bias-corrected acceleration, corrected by learned gains times the innovation (the
        update's change of the prior, per second), bounded by ``max_speed``, ``max_accel_bias``."""
        dt = step_dt.clamp_min(1e-3)[:, None]
        innovation = (p_w - prior.p_w) / dt
        v = (
            state["v"]
            + prior.imu["accel"] * dt
            + torch.sigmoid(self.velocity_gain_logit) * innovation
        )
        speed = v.norm(dim=-1, keepdim=True)
        b = state["b"] - torch.sigmoid(self.bias_gain_logit) * innovation / dt
        return {
            "v": v * (self.max_speed / speed.clamp_min(self.max_speed)),
            "b": b.clamp(-self.max_accel_bias, self.max_accel_bias),
            "h": prior.imu["h"],
        }

    def _ranging_yaw_step(self, x: dict[str, Tensor], p_w: Tensor, R_w: Tensor) -> Tensor:
        """[B] the ``ranging`` turn (rad about W's z) at the pose (p_w, R_w).

        One damped Gauss-Newton step in yaw alone: the residuals r of the measured ranges
        against those of the tags at the pose, their derivatives J = u . (z x R t) in yaw (u
        the anchor-to-tag unit vector, t the lever arm), Huber weights w, and the step
        ``heading_gain * sum(w J r) / sum(w J^2)``, bounded by ``max_heading_step``. A frame
        whose lever arms see no yaw (sum w J^2 ~ 0) does not turn.
        """
        arm_w, r, u = range_residuals(x, p_w, R_w, x["anchors_w"])
        d_arm = torch.stack([-arm_w[..., 1], arm_w[..., 0]], dim=-1)  # z x (R t), xy [B,M,2]
        J = (u[..., :2] * d_arm[:, :, None]).sum(-1)  # [B,M,A]
        w = huber_weights(x, r, self.heading_huber)
        info = (w * J * J).flatten(1).sum(-1)
        grad = (w * J * r).flatten(1).sum(-1)
        step = self.heading_gain * grad / info.clamp_min(1e-9)
        step = torch.where(info > 1e-6, step, torch.zeros_like(step))
        bound = self.max_heading_step
        return step.clamp(-bound, bound)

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
        """``batch`` with its anchor axis cut to the anchors each window measures (first, in
        their order), to the most any window measures rounded up to ``multiple`` (a compiled
        step meets few shapes). No estimate changes: an anchor no range measures reaches no
        output. Tunnel windows measure at most 10 of their 36 anchors."""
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
