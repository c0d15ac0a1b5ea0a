"""The state of a run and the rules that update it, around the graph network's measurements.

`PoseFilter` owns the recurrent state: the pose ``p`` [B,3], ``R`` [B,3,3] in W, and for the
variants with an IMU the velocity ``v`` [B,3] and accelerometer-bias estimate ``b`` [B,3] (in
W), the IMU network's GRU state ``h``, and with the learned gain the prior position's variance
``P`` [B,3] per axis of N. Per step it

1. **predicts** the prior: the previous estimate, moved by the IMU network's pose delta
   (positions add, rotations compose) where there is one (`predict`);
2. **updates** it with the graph network's `Measurement` (`update`): the translation applied
   whole (the paper's) or through a Kalman-like gain K = P / (P + S); the rotation applied
   (``graph``, the paper's) or replaced by a damped yaw step from the range residuals
   through the tags' lever arms (``ranging``, IMU variants); a planar body
   kept level at its height; the velocity and bias corrected like an alpha-beta-gamma
   filter's by learned gains times the update's innovation.

Its start (`initial_state`) is a pose, levelled with the first step's specific force for the
IMU variants, its height optionally fused with the train flights' heights.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor, nn

from nrio.geometry.nominal import points_n_to_w, points_w_to_n, rotations_w_to_n
from nrio.geometry.rotations import level_with_gravity, rotvec_to_rotmat, yaw_of, yaw_rotmat
from nrio.models.measurement import Measurement, huber_weights, range_residuals

ROTATION_CORRECTIONS = ("graph", "ranging")
CORRECTION_GAINS = ("full", "learned")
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


class PoseFilter(nn.Module):
    """Args:
    inertial: optional IMU network (an `nrio.models.inertial.InertialNet`, or a callable
        returning one): the prediction of IR-UG and IR-ULSG. Every sequence then needs IMU data.
    correction_gain: ``full`` (the paper's): the estimate is the prior plus the graph's
        translation. ``learned`` (IMU variants): K = P / (P + S) per axis of N applies it, P
        the prior's variance (grown by a learned process noise per second, shrunk to (1 - K) P
        by each update, started at ``start_pos_sigma``^2), S the graph's variance of its
        translation; the frames are averaged the way a filter averages them, over runs much
        longer than the training windows.
    process_noise: initial process noise (m^2/s per axis; learned) of ``learned``.
    start_pos_sigma: std (m per axis) of the start position of an online run (its ULS pose).
    start_height_prior: fuse the start's height with the train flights' heights (their mean
        and std, `set_start_height`, carried in the checkpoint): the inverse-variance mean of
        the start's z and theirs, and with ``learned`` P's z starts at the fused variance.
    rotation_correction: ``graph`` (the paper's) applies the graph's rotation; ``ranging``
        (IMU variants) ignores it and turns the yaw by
        ``heading_gain`` of the Gauss-Newton yaw step of the range residuals at the new
        position through the tags' lever arms (Huber-weighted at ``heading_huber``, at most
        ``max_heading_step`` rad a step). It may be switched on a trained model.
    velocity_gain, bias_gain: initial gains (learned, per axis) of the velocity and
        accelerometer-bias corrections by the update's innovation (IMU variants).
    max_speed, max_accel_bias: bounds (m/s, m/s^2 per axis) on the carried velocity and bias.
    """

    def __init__(
        self,
        inertial: nn.Module | Callable[[], nn.Module] | None = None,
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
    ):
        super().__init__()
        if inertial is not None and not isinstance(inertial, nn.Module):
            inertial = inertial()
        self.inertial = inertial
        if correction_gain not in CORRECTION_GAINS:
            raise ValueError(
                f"correction_gain must be one of {CORRECTION_GAINS}, not {correction_gain!r}"
            )
        self.correction_gain = correction_gain
        if self.learned_gain and inertial is None:
            raise ValueError(
                "correction_gain='learned' needs an IMU variant (ir_ug, ir_ulsg): the prior's "
                "variance grows with the IMU steps' durations"
            )
        if not (process_noise > 0 and start_pos_sigma > 0):
            raise ValueError(
                "process_noise and start_pos_sigma must be > 0, not "
                f"{process_noise!r}, {start_pos_sigma!r}"
            )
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
        if not 0 < heading_gain <= 1:
            raise ValueError(f"heading_gain must be in (0, 1], not {heading_gain!r}")
        self.heading_gain, self.heading_huber = float(heading_gain), float(heading_huber)
        self.max_heading_step = float(max_heading_step)
        self.max_speed, self.max_accel_bias = float(max_speed), float(max_accel_bias)
        if inertial is not None:
            self.velocity_gain_logit = nn.Parameter(_logit(velocity_gain).expand(3).clone())
            self.bias_gain_logit = nn.Parameter(_logit(bias_gain).expand(3).clone())

    # ------------------------------------------------------------------------ options
    @property
    def uses_imu(self) -> bool:
        return self.inertial is not None

    @property
    def learned_gain(self) -> bool:
        """Whether the graph's translation goes through the learned gain (``correction_gain``)."""
        return self.correction_gain == "learned"

    @property
    def feat_dim(self) -> int:
        """Width of the body-node features `predict` passes on."""
        return self.inertial.feat_dim if self.uses_imu else 0

    @property
    def rotation_correction(self) -> str:
        """``graph`` or ``ranging``: what corrects the prior's orientation."""
        return self._rotation_correction

    @rotation_correction.setter
    def rotation_correction(self, value: str) -> None:
        self.check_rotation_correction(value)
        self._rotation_correction = value

    def check_rotation_correction(self, value: str) -> None:
        """A ValueError unless this filter can take ``value`` as its rotation correction."""
        if value not in ROTATION_CORRECTIONS:
            raise ValueError(
                f"rotation_correction must be one of {ROTATION_CORRECTIONS}, not {value!r}"
            )
        if value == "ranging" and not self.uses_imu:
            raise ValueError(
                "rotation_correction='ranging' needs an IMU variant (ir_ug, ir_ulsg): without "
                "the IR's gyro the orientation has nothing to carry it"
            )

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
        f_b: Tensor | None = None,
        pos_sigma: Tensor | None = None,
        n_rot: Tensor | None = None,
    ) -> State:
        """The state before the first step: a pose (and a velocity, default 0).

        With ``f_b`` [B,3] (the first step's mean specific force, IMU variants) roll and pitch
        are levelled with gravity, only the yaw of ``R_w`` kept. ``pos_sigma`` [B] (m; default
        ``start_pos_sigma``): the start position's std. ``n_rot`` [B,3,3]: the first step's
        frame N, the axes of P (default: W's).
        """
        if self.uses_imu and f_b is not None:
            R_w = level_with_gravity(R_w, f_b)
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
            if n_rot is not None:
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

    @staticmethod
    def select(keep: Tensor, a: State, b: State) -> State:
        """Per item of the batch: state ``a`` where ``keep`` [B], else ``b`` (same keys)."""
        out = {}
        for key, va in a.items():
            m = keep[None, :, None] if key == "h" else keep.view(-1, *([1] * (va.dim() - 1)))
            out[key] = torch.where(m, va, b[key])  # the GRU state is [layers, B, H]
        return out

    @staticmethod
    def mean_specific_force(imu: Tensor, imu_mask: Tensor) -> Tensor:
        """[..., 3] mean accelerometer sample of a step from ``imu`` [..., S, 6]."""
        m = imu_mask.to(imu.dtype)[..., None]
        return (imu[..., :3] * m).sum(-2) / m.sum(-2).clamp_min(1)

    # ------------------------------------------------------------------------- a step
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
        ``frame``: center [B,3], axes [B,3,3]), and the step's outputs (`RangingOdometry.step`)."""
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
