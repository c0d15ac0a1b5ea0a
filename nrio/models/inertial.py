"""IR: the paper's IMU recurrent network (1D-CNN -> 2-layer GRU -> MLP heads).

For each UWB step the IMU samples since the previous step are rotated to W with the previous
pose estimate and gravity is removed (``a^W = R a^B - g``, ``w^W = R w^B``, the paper's eq. 1);
a 1D-CNN runs over the samples, a masked sum pools them, a 2-layer GRU whose hidden state
carries across steps fuses them with the past, and two MLP heads regress the pose delta in W
and the inertial features that join the graph's body node.

Variable numbers of samples per step are handled by **padding with a mask** (not resampling):
each sample carries its own integration weight ``dt`` (time since the previous sample), padded
slots are zeroed before and after the convolutions, and the pooling is a dt-weighted sum, so
IMU rate changes and dropped samples enter as what they are.

Two additions to the paper, both because the fusion runs from short training windows:
- **Kinematic skip.** The delta head regresses a *correction* of the constant-acceleration
  prediction ``v dt + 1/2 a dt^2`` (and of the summed gyro increments for the rotation), whose
  velocity ``v`` is the model's own estimate carried in the recurrent state (see
  `nrio.models.fusion`). The network's last layers start at zero, so an untrained IR is a
  strapdown integrator, not a random displacement.
- **Velocity input.** The GRU also sees that velocity estimate: over a window that starts in
  motion, the IMU alone cannot tell a constant velocity from rest.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from nrio.geometry.rotations import rotvec_to_rotmat
from nrio.models.uwb_gat import mlp

IMU_IN = 8  # per sample: a^W dt-scaled (3), w^W (3), dt (1), valid (1)


class InertialNet(nn.Module):
    """Args:
    feat_dim: size of the inertial features given to the graph's body node.
    channels: 1D-CNN channels (two layers, kernel ``kernel``).
    hidden: GRU hidden size (``gru_layers`` layers; the paper: 2).
    gravity: m/s^2, removed along W's z (W's z axis points up).
    accel_scale, gyro_scale, vel_scale: units (m/s^2, rad/s, m/s) of the network inputs.
    delta_scale: metres (radians) per unit of the pose-delta correction.
    """

    def __init__(
        self,
        feat_dim: int = 16,
        channels: int = 32,
        kernel: int = 3,
        hidden: int = 64,
        gru_layers: int = 2,
        gravity: float = 9.81,
        accel_scale: float = 1.0,
        gyro_scale: float = 1.0,
        vel_scale: float = 1.0,
        delta_scale: float = 0.05,
    ):
        super().__init__()
        self.feat_dim, self.hidden, self.gru_layers = feat_dim, hidden, gru_layers
        self.gravity = float(gravity)
        self.accel_scale, self.gyro_scale = float(accel_scale), float(gyro_scale)
        self.vel_scale, self.delta_scale = float(vel_scale), float(delta_scale)
        pad = kernel // 2
        self.conv = nn.ModuleList(
            [
                nn.Conv1d(IMU_IN, channels, kernel, padding=pad),
                nn.Conv1d(channels, channels, kernel, padding=pad),
            ]
        )
        self.act = nn.ELU()
        # GRU input: pooled CNN features, the integrated increments, the velocity, the step dt
        self.gru = nn.GRU(channels + 6 + 3 + 1, hidden, num_layers=gru_layers, batch_first=True)
        self.delta_head = mlp([hidden, hidden, 6])
        self.feat_head = mlp([hidden, hidden, feat_dim])
        nn.init.zeros_(self.delta_head[-1].weight)
        nn.init.zeros_(self.delta_head[-1].bias)

    def initial_state(self, batch: int, like: Tensor) -> Tensor:
        return like.new_zeros(self.gru_layers, batch, self.hidden)

    def forward(
        self,
        imu_b: Tensor,
        imu_dt: Tensor,
        imu_mask: Tensor,
        R_w: Tensor,
        v_w: Tensor,
        step_dt: Tensor,
        h: Tensor,
        bias_w: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """One step for B items.

        Args:
            imu_b: [B, S, 6] specific force (m/s^2) and rate (rad/s) in B, padded.
            imu_dt: [B, S] integration weight of each sample (s); imu_mask: [B, S].
            R_w: [B, 3, 3] the previous orientation estimate (B -> W).
            v_w: [B, 3] the current velocity estimate in W.
            step_dt: [B] seconds since the previous step.
            h: [L, B, H] GRU state.
            bias_w: [B, 3] optional accelerometer-bias estimate in W, removed from the samples.

        Returns:
            ``delta_p`` [B,3] (m, W), ``delta_R`` [B,3,3] (left increment in W), ``accel`` [B,3]
            (mean gravity-free acceleration in W over the step), ``feat`` [B,F], ``h``.
        """
        m = imu_mask.to(imu_b.dtype)
        w = imu_dt * m  # [B,S]
        acc_w = (R_w[:, None] @ imu_b[..., :3, None])[..., 0]  # [B,S,3]
        acc_w = acc_w - acc_w.new_tensor([0.0, 0.0, self.gravity])
        if bias_w is not None:
            acc_w = acc_w - bias_w[:, None]
        gyr_w = (R_w[:, None] @ imu_b[..., 3:, None])[..., 0]
        acc_w, gyr_w = acc_w * m[..., None], gyr_w * m[..., None]
        dt = step_dt.clamp_min(1e-3)
        # integrated increments over the step: velocity change and rotation vector (in W)
        dv = (acc_w * w[..., None]).sum(1)  # [B,3]
        dtheta = (gyr_w * w[..., None]).sum(1)
        accel = dv / dt[:, None]
        # the constant-acceleration prediction, which the network corrects
        dp_kin = v_w * dt[:, None] + 0.5 * dv * dt[:, None]

        x = torch.cat(
            [
                acc_w / self.accel_scale,
                gyr_w / self.gyro_scale,
                (w / dt[:, None])[..., None],
                m[..., None],
            ],
            dim=-1,
        ).transpose(1, 2)  # [B, C, S]
        for conv in self.conv:
            x = self.act(conv(x)) * m[:, None]
        pooled = (x * (w / dt[:, None])[:, None]).sum(-1)  # dt-weighted mean over the step
        g_in = torch.cat(
            [
                pooled,
                accel / self.accel_scale,
                dtheta / dt[:, None] / self.gyro_scale,
                v_w / self.vel_scale,
                dt[:, None],
            ],
            dim=-1,
        )
        out, h = self.gru(g_in[:, None], h)
        out = out[:, 0]
        corr = self.delta_head(out)
        delta_p = dp_kin + corr[:, :3] * self.delta_scale
        delta_R = rotvec_to_rotmat(dtheta + corr[:, 3:] * self.delta_scale)
        return {
            "delta_p": delta_p,
            "delta_R": delta_R,
            "accel": accel,
            "feat": self.feat_head(out),
            "h": h,
        }
