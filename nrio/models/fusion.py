"""The recurrent ranging(-inertial) odometry model: one step = prior -> graph -> pose.

Variants are compositions of the same parts (chosen by config, never by subclassing):
- UG: the graph network alone; its prior is its own previous estimate.
- ULSG: UG whose body node also carries the least-squares (ULS) x, y in N.
- IR-UG / IR-ULSG: an IMU network (`nrio.models.inertial.InertialNet`) predicts the pose delta
  since the previous step; the prior is the previous estimate (+) that delta (positions add,
  rotations compose) and the inertial features join the body node.

Per step k the model works in that step's nominal frame N_k: the prior is transformed W -> N_k,
the network predicts the pose in N_k, and the estimate is transformed back to W to become the
next step's prior. Steps without any range return the prior unchanged.

The recurrent state is a dict: ``p`` [B,3] and ``R`` [B,3,3] (the pose in W), plus for the IR
variants ``v`` [B,3] (velocity in W) and ``h`` (the GRU state), and with
``correction_gain="learned"`` ``P`` [B,3] (the prior position's variance per axis of N, m^2).
The velocity is carried like an alpha-beta-gamma filter's: predicted with the IMU's
acceleration minus an accelerometer-bias estimate ``b``, then both corrected by learned gains
times the graph's correction of the prior (docs/architecture.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import roma
import torch
from torch import Tensor, nn

from nrio.geometry.nominal import points_n_to_w, points_w_to_n, rotations_w_to_n
from nrio.geometry.rotations import level_with_gravity, rotmat_to_6d, yaw_of, yaw_rotmat
from nrio.graphs.builder import (
    build_dense_graphs,
    build_graphs,
    build_graphs_auto,
    build_padded_graphs,
)

GRAPH_BUILDERS = {
    "auto": build_graphs_auto,
    "dense": build_dense_graphs,
    "padded": build_padded_graphs,
    "sparse": build_graphs,
}
ROTATION_CORRECTIONS = ("graph", "none", "ranging")
CORRECTION_GAINS = ("full", "learned")

STEP_INPUTS = ("n_center", "n_rot", "ranges", "mask", "uls_pos_w", "uls_valid", "uls_R_w")
IMU_INPUTS = ("imu", "imu_dt", "imu_mask", "step_dt")
STATIC_INPUTS = ("anchors_w", "tags_b", "tag_valid", "planar", "height")
State = dict[str, Tensor]
ANCHOR_DIM, TAG_DIM, POSE_DIM = 4, 3, 9  # anchor (xyz in N, range), tag (xyz in B), pose (xyz, 6-D)


def _logit(p: float) -> Tensor:
    p = min(max(float(p), 1e-4), 1 - 1e-4)
    return torch.tensor(math.log(p / (1 - p)))


class RangingOdometry(nn.Module):
    """Args:
    graph_net: a callable (anchor_dim, tag_dim, body_dim) -> nn.Module (a Hydra partial of
        `nrio.models.uwb_gat.UWBGraphNet`).
    name: the variant's name (ug, ulsg, ir_ug, ir_ulsg), used for metric keys.
    inertial: optional IMU network (an `InertialNet`, or a callable returning one): IR-UG and
        IR-ULSG. Every sequence then needs IMU data.
    use_ls: add the ULS x, y in N, its offset from the prior and its validity to the body node
        (ULSG).
    ls_rotation: with ``use_ls``, also add the ULS orientation in N (6-D); the paper gives the
        network the ULS x, y only, which leaves the heading to drift on long online runs.
    prior_residual: add to each anchor node the measured range minus the one predicted from
        the prior, and the unit vector from the anchor to the prior's tag position (inputs the
        paper's network has to derive itself; off in the paper-faithful configs).
    prior_gn_step: add to the body node the position step of one Gauss-Newton (Kalman)
        update of the prior by this step's ranges, in N: ``(J^T W J + Lambda)^-1 J^T W r``
        with J the anchor-to-tag unit vectors at the prior, r the range residuals, W Huber
        weights (``gn_huber``) over ``gn_range_sigma``^2 and Lambda the prior's information
        (1 / P per axis with ``correction_gain="learned"``, else 1 / ``gn_prior_sigma``^2),
        and the log of the update's variance per axis (6 numbers, in ``residual_scale``
        units). What a filter would do with the ranges, handed to the network: from the
        per-anchor residuals of ``prior_residual`` it would have to learn to invert J^T W J
        itself, and inside the anchors' hull its corrections stayed 3 x the ESKF's error
        (docs/results/README.md, session 15).
    gn_range_sigma, gn_huber, gn_prior_sigma: m; see ``prior_gn_step``.
    length_scale: metres per unit of the networks' length inputs and outputs (≈ the scene's
        radius), so that indoor and tunnel inputs have similar magnitudes.
    residual_scale: metres per unit of the small error-like inputs (range residuals at the
        prior, ULS minus prior): centimetre signals would otherwise reach the network as ~0.01
        next to inputs of ~1, and training can stall for epochs before it uses them.
    velocity_gain: initial gain of the velocity correction (IR variants; learned, per axis).
    bias_gain: initial gain of the acceleration-bias correction (IR variants; learned, per
        axis): with it the velocity state is an alpha-beta-gamma filter's, which a constant
        accelerometer bias cannot drag away.
    max_speed, max_accel_bias: physical bounds (m/s, m/s^2 per axis) on the carried velocity
        and bias (IR variants): a wrong graph correction fed back through the gains can
        otherwise grow the state without bound (seen once in the tunnel: a 1e11 m estimate).
    rotation_correction: ``graph`` (the paper's) applies the graph's rotation output to the
        prior's orientation; ``none`` ignores it, so that the orientation is the prior's alone
        (the IR's integrated gyro): an ablation for the IR variants, whose heading the graph's
        rotation corrections can drift away (docs/results/README.md). It may be switched on a
        trained model (``model.rotation_correction = "none"``, `bench/recovery.py`).
        ``ranging`` (IR variants) ignores it too and turns the yaw instead by a fraction
        ``heading_gain`` of the per-frame Gauss-Newton yaw step of the range residuals at
        the new position, through the tags' lever arms (Huber-weighted, `_ranging_yaw_step`):
        one frame's lever arms of decimetres give a noisy heading, the gyro carries it
        between frames, and the small gain averages the frames the way a Kalman filter
        with a steady gain does. It needs no training and may be switched on a trained model.
    correction_gain: ``full`` (the paper's): the estimate is the prior plus the graph's
        translation. ``learned`` (IR variants): a Kalman-like gain per axis of N applies it,
        K = P / (P + S), where P is the prior position's variance, carried in the state (grown
        by a learned process noise per second, shrunk to (1 - K) P by each update, set at the
        start from ``start_pos_sigma``) and S the graph's own variance of its correction (three
        more outputs of its head, in ``residual_scale`` units, exp-parametrised); the body node
        sees log P. Far outside the anchors' hull one frame's ranges see the height poorly:
        with the gain the frames are averaged the way a filter averages them, over runs much
        longer than the training windows (docs/architecture.md).
    process_noise: initial process noise (m^2/s per axis; learned) of ``learned``.
    start_pos_sigma: std (m per axis) of the start position of an online run (its ULS pose),
        P's start value with ``learned``.
    start_height_prior: fuse the start position's height with the heights of the train flights
        (their mean and std, `set_start_height`, carried in the checkpoint): the start z is
        the inverse-variance mean of the start's own z (std ``pos_sigma``, `initial_state`)
        and the prior's, and with ``learned`` P's z starts at the fused variance. Far outside
        the anchors' hull a ULS height is metres off, further than the flights' heights
        spread; the bound of `nrio.sim.report` starts from the same prior.
    heading_gain: fraction of the per-frame yaw step applied per step (``ranging``).
    heading_huber: metres; range residuals beyond it are down-weighted (NLOS, multipath).
    max_heading_step: bound (rad) on one step's ``ranging`` turn.
    graph_layout: how a step's graphs reach the graph network: ``dense`` (padded tensors,
        `nrio.graphs.builder.DenseGraphs`: masked softmaxes, no scatter), ``sparse``
        (`torch_geometric` `HeteroData`), ``auto`` (default: dense where at least half of the
        padded slots are measured, as in an online step or an indoor batch; sparse for batches
        of windows spread over many anchors) or ``padded`` (dense without dropping the anchors
        no tag measures: shapes that never depend on the data, for `torch.compile`,
        ``module.compile``). The same graphs and the same outputs to float
        rounding (tests/models/test_fast_paths.py); they differ in speed only
        (bench/results.md).
    """

    def __init__(
        self,
        graph_net: Callable[..., nn.Module],
        name: str = "ug",
        inertial: nn.Module | Callable[[], nn.Module] | None = None,
        use_ls: bool = False,
        ls_rotation: bool = False,
        prior_residual: bool = False,
        prior_gn_step: bool = False,
        gn_range_sigma: float = 0.1,
        gn_huber: float = 0.3,
        gn_prior_sigma: float = 0.3,
        length_scale: float = 1.0,
        residual_scale: float = 0.1,
        velocity_gain: float = 0.2,
        bias_gain: float = 0.02,
        max_speed: float = 20.0,
        max_accel_bias: float = 1.0,
        graph_layout: str = "auto",
        rotation_correction: str = "graph",
        heading_gain: float = 0.05,
        heading_huber: float = 0.3,
        max_heading_step: float = 0.02,
        correction_gain: str = "full",
        process_noise: float = 0.1,
        start_pos_sigma: float = 1.0,
        start_height_prior: bool = False,
    ):
        super().__init__()
        self.name = name
        self.use_ls = use_ls
        self.ls_rotation = ls_rotation and use_ls
        self.prior_residual = prior_residual
        self.prior_gn_step = bool(prior_gn_step)
        if not (gn_range_sigma > 0 and gn_huber > 0 and gn_prior_sigma > 0):
            raise ValueError(
                "gn_range_sigma, gn_huber and gn_prior_sigma must be > 0, not "
                f"{gn_range_sigma!r}, {gn_huber!r}, {gn_prior_sigma!r}"
            )
        self.gn_range_sigma, self.gn_huber = float(gn_range_sigma), float(gn_huber)
        self.gn_prior_sigma = float(gn_prior_sigma)
        self.length_scale = float(length_scale)
        self.residual_scale = float(residual_scale)
        if inertial is not None and not isinstance(inertial, nn.Module):
            inertial = inertial()
        self.inertial = inertial
        feat_dim = inertial.feat_dim if inertial is not None else 0
        if correction_gain not in CORRECTION_GAINS:
            raise ValueError(
                f"correction_gain must be one of {CORRECTION_GAINS}, not {correction_gain!r}"
            )
        self.correction_gain = correction_gain
        if self.learned_gain and inertial is None:
            raise ValueError(
                f"model {name}: correction_gain='learned' needs an IMU variant (ir_ug, ir_ulsg): "
                "the prior's variance grows with the IMU steps' durations"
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
        body_dim = POSE_DIM + (5 if use_ls else 0) + (6 if self.ls_rotation else 0) + feat_dim
        body_dim += 3 * int(self.learned_gain) + 6 * int(self.prior_gn_step)
        graph_kw = {"out_dim": 9} if self.learned_gain else {}
        self.graph_net = graph_net(
            anchor_dim=ANCHOR_DIM + 4 * int(prior_residual),
            tag_dim=TAG_DIM,
            body_dim=body_dim,
            **graph_kw,
        )
        if self.learned_gain:  # softplus^-1 of the initial process noise, per axis
            q = torch.tensor(float(process_noise))
            raw = q + torch.log(-torch.expm1(-q))
            self.process_noise_raw = nn.Parameter(raw.expand(3).clone())
        self.max_speed, self.max_accel_bias = float(max_speed), float(max_accel_bias)
        if graph_layout not in GRAPH_BUILDERS:
            choices = sorted(GRAPH_BUILDERS)
            raise ValueError(f"graph_layout must be one of {choices}, not {graph_layout!r}")
        self.graph_layout = graph_layout
        self.rotation_correction = rotation_correction
        if not 0 < heading_gain <= 1:
            raise ValueError(f"heading_gain must be in (0, 1], not {heading_gain!r}")
        self.heading_gain, self.heading_huber = float(heading_gain), float(heading_huber)
        self.max_heading_step = float(max_heading_step)
        if inertial is not None:
            self.velocity_gain_logit = nn.Parameter(_logit(velocity_gain).expand(3).clone())
            self.bias_gain_logit = nn.Parameter(_logit(bias_gain).expand(3).clone())

    @property
    def uses_imu(self) -> bool:
        return self.inertial is not None

    def set_start_height(self, mean: float, std: float) -> None:
        """The height prior of ``start_height_prior`` (m, in W): the train flights' heights."""
        if not self.start_height_prior:
            raise ValueError(f"model {self.name}: set_start_height needs start_height_prior=true")
        if not (math.isfinite(mean) and math.isfinite(std) and std > 0):
            raise ValueError(
                f"start height prior: mean {mean!r} and std {std!r} must be finite, the std > 0"
            )
        self.start_height.copy_(torch.tensor([float(mean), float(std)]))

    @property
    def learned_gain(self) -> bool:
        """Whether the graph's translation goes through the learned gain (``correction_gain``)."""
        return self.correction_gain == "learned"

    @property
    def rotation_correction(self) -> str:
        """``graph``, ``none`` or ``ranging``: what corrects the prior's orientation."""
        return self._rotation_correction

    @rotation_correction.setter
    def rotation_correction(self, value: str) -> None:
        self.check_rotation_correction(value)
        self._rotation_correction = value

    def check_rotation_correction(self, value: str) -> None:
        """A ValueError unless this model can take ``value`` as its rotation correction."""
        if value not in ROTATION_CORRECTIONS:
            raise ValueError(
                f"rotation_correction must be one of {ROTATION_CORRECTIONS}, not {value!r}"
            )
        if value in ("none", "ranging") and not self.uses_imu:
            raise ValueError(
                f"model {self.name}: rotation_correction={value!r} needs an IMU variant (ir_ug, "
                "ir_ulsg): without the IR's gyro the orientation has nothing to carry it"
            )

    @property
    def step_inputs(self) -> tuple[str, ...]:
        """The per-step tensors `step` reads (besides the static ones)."""
        return STEP_INPUTS + (IMU_INPUTS if self.uses_imu else ())

    def initial_state(
        self,
        p_w: Tensor,
        R_w: Tensor,
        v_w: Tensor | None = None,
        f_b: Tensor | None = None,
        pos_sigma: Tensor | None = None,
        n_rot: Tensor | None = None,
    ) -> State:
        """The recurrent state before the first step: a pose (and a velocity, default 0).

        With ``f_b`` [B,3] (the mean specific force of the first step, IR variants) roll and
        pitch are levelled with gravity and only the yaw of ``R_w`` is kept: a ULS orientation
        from lever arms of decimetres is too tilted to remove gravity with. ``pos_sigma`` [B]
        (m; default ``start_pos_sigma``): the start position's std, P's start with
        ``correction_gain="learned"`` and the weight of its height against the prior of
        ``start_height_prior``. ``n_rot`` [B,3,3]: the first step's nominal frame, in which P
        is carried per axis (default: N's axes are W's; it matters only when the height
        prior makes the start's variance differ between axes).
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
            state["b"] = torch.zeros_like(p_w)  # accelerometer bias estimate, in W
            state["h"] = self.inertial.initial_state(p_w.shape[0], p_w)
        if self.learned_gain:  # the diagonal of R^T diag(var_W) R: the variance per axis of N
            if n_rot is not None:
                pos_var = (n_rot.to(p_w.dtype) ** 2 * pos_var[..., None]).sum(-2)
            state["P"] = pos_var
        return state

    def _height_prior(self) -> tuple[float, float]:
        """(mean, std) of the train flights' heights; a ValueError if they were never set."""
        mean, std = (float(v) for v in self.start_height)
        if not (math.isfinite(mean) and math.isfinite(std)):
            raise ValueError(
                f"model {self.name}: a height prior is used but no height prior was set "
                "(set_start_height: nrio-train fits it on the train flights)"
            )
        return mean, std

    def _with_height_prior(self, p_w: Tensor, pos_var: Tensor) -> tuple[Tensor, Tensor]:
        """The start position and its variance [B,3], z fused with the height prior."""
        mean, std = self._height_prior()
        w_start, w_prior = 1.0 / pos_var[:, 2], 1.0 / std**2
        z = (p_w[:, 2] * w_start + mean * w_prior) / (w_start + w_prior)
        p_w = torch.cat([p_w[:, :2], z[:, None]], -1)
        pos_var = torch.cat([pos_var[:, :2], (1.0 / (w_start + w_prior))[:, None]], -1)
        return p_w, pos_var

    # ------------------------------------------------------------------------------ step
    def step(
        self, state: State, x: dict[str, Tensor], layout: str | None = None
    ) -> tuple[State, dict[str, Tensor]]:
        """One time step for a batch of B items.

        Args:
            state: the recurrent state (see `initial_state`): the previous estimate in W.
            x: step inputs: ``anchors_w`` [B,A,3], ``tags_b`` [B,M,3], ``tag_valid`` [B,M],
                ``n_center`` [B,3], ``n_rot`` [B,3,3], ``ranges``/``mask`` [B,M,A],
                ``uls_pos_w`` [B,3], ``uls_R_w`` [B,3,3], ``uls_valid`` [B], ``planar`` [B],
                ``height`` [B]; for the IR variants ``imu`` [B,S,6], ``imu_dt``/``imu_mask``
                [B,S], ``step_dt`` [B].
            layout: the graph layout of this step (default ``graph_layout``); ``padded`` for a
                step under `torch.compile` (`nrio.graphs.builder.build_padded_graphs`).

        Returns:
            the new state and the outputs ``p_w`` [B,3], ``R_w`` [B,3,3] (the estimate in W),
            ``p_n``, ``R_n`` (in N), and ``delta_w`` [B,3] (the IMU network's position delta,
            IR variants).
        """
        s = self.length_scale
        # Unmeasured entries may hold anything (NaN included): they must never reach a network.
        x = dict(x, ranges=torch.where(x["mask"], x["ranges"], torch.zeros_like(x["ranges"])))
        c, Rn = x["n_center"], x["n_rot"]
        p_w, R_w = state["p"], state["R"]
        outputs: dict[str, Tensor] = {}
        feats: list[Tensor] = []
        if self.uses_imu:
            ir = self.inertial(
                x["imu"],
                x["imu_dt"],
                x["imu_mask"],
                R_w,
                state["v"],
                x["step_dt"],
                state["h"],
                state["b"],
            )
            p_w = p_w + ir["delta_p"]  # the prior: previous estimate (+) the IMU delta
            R_w = ir["delta_R"] @ R_w
            outputs["delta_w"] = ir["delta_p"]
            feats.append(ir["feat"])
        if self.learned_gain:  # the prior's variance, grown over the step
            q = nn.functional.softplus(self.process_noise_raw)
            P = state["P"] + q * x["step_dt"].clamp_min(0)[:, None]
            feats.append(torch.log(P / self.residual_scale**2).clamp(-10.0, 10.0) / 5.0)
        p_n = points_w_to_n(p_w, c, Rn)  # [B,3] the prior in N
        R_n = rotations_w_to_n(R_w, Rn)  # [B,3,3]
        anchors_n = points_w_to_n(x["anchors_w"], c[:, None], Rn[:, None])  # [B,A,3]
        body = [p_n / s, rotmat_to_6d(R_n)]
        if self.use_ls:
            uls_n = points_w_to_n(x["uls_pos_w"], c, Rn)
            valid = x["uls_valid"].to(p_n.dtype)[:, None]
            # ULSG: the ULS x, y in N, and how far the prior is from it (in residual units)
            body += [
                uls_n[:, :2] / s * valid,
                (uls_n[:, :2] - p_n[:, :2]).clamp(-1.0, 1.0) / self.residual_scale * valid,
                valid,
            ]
            if self.ls_rotation:
                body.append(rotmat_to_6d(rotations_w_to_n(x["uls_R_w"], Rn)) * valid)
        body += feats
        extra = None
        if self.prior_residual or self.prior_gn_step:
            resid, u = self._prior_geometry(x, p_n, R_n, anchors_n)  # once for both uses
        if self.prior_gn_step:
            var = P if self.learned_gain else torch.full_like(p_n, self.gn_prior_sigma**2)
            step, post_var = self._gn_step(x, resid, u, var)
            body += [
                step.clamp(-1.0, 1.0) / self.residual_scale,
                torch.log(post_var / self.residual_scale**2).clamp(-10.0, 10.0) / 5.0,
            ]
        if self.prior_residual:  # per measurement: the residual and direction at the prior
            extra = torch.cat([resid.clamp(-1.0, 1.0)[..., None] / self.residual_scale, u], -1)
        graph = GRAPH_BUILDERS[layout or self.graph_layout](
            anchors_n / s,
            x["ranges"] / s,
            x["mask"],
            x["tags_b"] / s,
            x["tag_valid"],
            torch.cat(body, dim=-1),
            anchor_extra=extra,
        )
        out = self.graph_net(graph)  # [B,6] (learned gain: [B,9])
        has = x["mask"].flatten(1).any(-1)[:, None]  # steps without ranges keep their prior
        correction = out[:, :3] * s
        if self.learned_gain:
            S = self.residual_scale**2 * torch.exp(out[:, 6:9].clamp(-10.0, 10.0))
            K = torch.where(has, P / (P + S), torch.zeros_like(P))
            correction, P = K * correction, (1 - K) * P
            outputs["gain"] = K
        p_new_n = p_n + torch.where(has, correction, torch.zeros_like(p_n))
        turn = has if self._rotation_correction == "graph" else torch.zeros_like(has)
        dR = roma.rotvec_to_rotmat(torch.where(turn, out[:, 3:6], torch.zeros_like(p_n)))
        R_new_n = R_n @ dR
        p_new_w = points_n_to_w(p_new_n, c, Rn)
        R_new_w = Rn @ R_new_n
        # Planar sequences: the body stays level at its known height.
        planar = x["planar"][:, None]
        p_new_w = torch.where(
            planar, torch.cat([p_new_w[:, :2], x["height"][:, None]], dim=-1), p_new_w
        )
        if self._rotation_correction == "ranging":
            R_new_w = yaw_rotmat(self._ranging_yaw_step(x, p_new_w, R_new_w)) @ R_new_w
        R_new_w = torch.where(planar[..., None], yaw_rotmat(yaw_of(R_new_w)), R_new_w)
        new_state = {"p": p_new_w, "R": R_new_w}
        if self.uses_imu:
            dt = x["step_dt"].clamp_min(1e-3)[:, None]
            gain = torch.sigmoid(self.velocity_gain_logit)
            innovation = (p_new_w - p_w) / dt  # the graph's correction of the prior, per second
            v_pred = state["v"] + ir["accel"] * dt  # accel: bias-corrected by the IR
            v = v_pred + gain * innovation
            speed = v.norm(dim=-1, keepdim=True)
            new_state["v"] = v * (self.max_speed / speed.clamp_min(self.max_speed))
            b = state["b"] - torch.sigmoid(self.bias_gain_logit) * innovation / dt
            new_state["b"] = b.clamp(-self.max_accel_bias, self.max_accel_bias)
            new_state["h"] = ir["h"]
            if self.learned_gain:
                new_state["P"] = P
        outputs.update(
            p_w=p_new_w,
            R_w=R_new_w,
            p_n=points_w_to_n(p_new_w, c, Rn),
            R_n=rotations_w_to_n(R_new_w, Rn),
        )
        return new_state, outputs

    def _ranging_yaw_step(self, x: dict[str, Tensor], p_w: Tensor, R_w: Tensor) -> Tensor:
        """[B] the ``ranging`` turn (rad about W's z) at the pose (p_w, R_w).

        One damped Gauss-Newton step in yaw alone: the residuals r of the measured ranges
        against those of the tags at the pose, their derivatives J = u . (z x R t) in yaw (u
        the anchor-to-tag unit vector, t the lever arm), Huber weights w, and the step
        ``heading_gain * sum(w J r) / sum(w J^2)``, bounded by ``max_heading_step``. A frame
        whose lever arms see no yaw (sum w J^2 ~ 0) does not turn.
        """
        arm_w = (R_w[:, None] @ x["tags_b"][..., None])[..., 0]  # [B,M,3]
        diff = (arm_w + p_w[:, None])[:, :, None] - x["anchors_w"][:, None]  # [B,M,A,3]
        pred = diff.norm(dim=-1).clamp_min(1e-6)
        u = diff / pred[..., None]
        d_arm = torch.stack([-arm_w[..., 1], arm_w[..., 0]], dim=-1)  # z x (R t), xy [B,M,2]
        J = (u[..., :2] * d_arm[:, :, None]).sum(-1)  # [B,M,A]
        m = (x["mask"] & x["tag_valid"][..., None]).to(p_w.dtype)
        r = (x["ranges"] - pred) * m
        w = m * (self.heading_huber / r.abs().clamp_min(self.heading_huber))
        info = (w * J * J).flatten(1).sum(-1)
        grad = (w * J * r).flatten(1).sum(-1)
        step = self.heading_gain * grad / info.clamp_min(1e-9)
        step = torch.where(info > 1e-6, step, torch.zeros_like(step))
        bound = self.max_heading_step
        return step.clamp(-bound, bound)

    @staticmethod
    def _prior_geometry(
        x: dict[str, Tensor], p_n: Tensor, R_n: Tensor, anchors_n: Tensor
    ) -> tuple[Tensor, Tensor]:
        """The range residuals [B,M,A] at the prior (0 where not measured) and the
        anchor-to-tag unit vectors [B,M,A,3] (d range / d tag position), in N."""
        tags_n = (R_n[:, None] @ x["tags_b"][..., None])[..., 0] + p_n[:, None]  # [B,M,3]
        diff = tags_n[:, :, None] - anchors_n[:, None]  # [B,M,A,3]
        pred = diff.norm(dim=-1).clamp_min(1e-6)  # [B,M,A]
        return (x["ranges"] - pred) * x["mask"], diff / pred[..., None]

    def _gn_step(
        self, x: dict[str, Tensor], r: Tensor, u: Tensor, var: Tensor
    ) -> tuple[Tensor, Tensor]:
        """``prior_gn_step``: the position step [B,3] and its variance per axis [B,3], in N, of
        one Huber-weighted Gauss-Newton update of the prior (variance ``var`` [B,3]), from its
        residuals ``r`` and unit vectors ``u`` (`_prior_geometry`)."""
        m = (x["mask"] & x["tag_valid"][..., None]).to(r.dtype)
        w = m * (self.gn_huber / r.abs().clamp_min(self.gn_huber)) / self.gn_range_sigma**2
        u = u.flatten(1, 2)  # [B,MA,3]
        w = w.flatten(1)[..., None]
        H = (u * w).transpose(1, 2) @ u + torch.diag_embed(1.0 / var.clamp_min(1e-8))
        g = ((u * w) * r.flatten(1)[..., None]).sum(1)  # [B,3]
        H_inv = torch.linalg.inv(H)
        return (H_inv @ g[..., None])[..., 0], torch.diagonal(H_inv, dim1=-2, dim2=-1)

    @staticmethod
    def mean_specific_force(imu: Tensor, imu_mask: Tensor) -> Tensor:
        """[..., 3] mean accelerometer sample of a step from ``imu`` [..., S, 6]."""
        m = imu_mask.to(imu.dtype)[..., None]
        return (imu[..., :3] * m).sum(-2) / m.sum(-2).clamp_min(1)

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
