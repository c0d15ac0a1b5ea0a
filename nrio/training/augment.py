"""Augmentations a robot would meet, applied to training batches (small callables)."""

from __future__ import annotations

import torch
from torch import Tensor


class AnchorDropout:
    """Drop each anchor of each window with probability ``p`` for the whole window, and each
    single measurement with probability ``p_measurement`` (packet loss)."""

    def __init__(self, p: float = 0.1, p_measurement: float = 0.02):
        self.p, self.p_measurement = p, p_measurement

    def __call__(
        self, batch: dict[str, Tensor], g: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        mask = batch["mask"]  # [B,K,M,A]
        B, K, M, A = mask.shape
        keep_anchor = torch.rand(B, 1, 1, A, generator=g) >= self.p
        keep_meas = torch.rand(B, K, M, A, generator=g) >= self.p_measurement
        batch = dict(batch)
        batch["mask"] = mask & keep_anchor & keep_meas
        batch["ranges"] = batch["ranges"] * batch["mask"]
        return batch


class RangeNoise:
    """Add Gaussian noise of ``sigma`` metres to every valid range."""

    def __init__(self, sigma: float = 0.02):
        self.sigma = sigma

    def __call__(
        self, batch: dict[str, Tensor], g: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        batch = dict(batch)
        noise = torch.randn(batch["ranges"].shape, generator=g, dtype=batch["ranges"].dtype)
        batch["ranges"] = (batch["ranges"] + self.sigma * noise).clamp_min(0.01) * batch["mask"]
        return batch


class ImuBias:
    """Add a random constant bias per window to the IMU samples (accelerometer ``accel_sigma``
    m/s^2, gyroscope ``gyro_sigma`` rad/s per axis): training windows are short, and without
    this the network learns to trust an integration whose drift only shows over many seconds."""

    def __init__(self, accel_sigma: float = 0.05, gyro_sigma: float = 0.002):
        self.accel_sigma, self.gyro_sigma = accel_sigma, gyro_sigma

    def __call__(
        self, batch: dict[str, Tensor], g: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        if "imu" not in batch:
            return batch
        imu = batch["imu"]  # [B,K,S,6]
        B = imu.shape[0]
        scale = imu.new_tensor([self.accel_sigma] * 3 + [self.gyro_sigma] * 3)
        bias = torch.randn(B, 1, 1, 6, generator=g, dtype=imu.dtype) * scale
        batch = dict(batch)
        batch["imu"] = imu + bias * batch["imu_mask"][..., None].to(imu.dtype)
        return batch


# config key under ``augment`` -> augmentation (applied in this order)
AUGMENTATIONS = {"anchor_dropout": AnchorDropout, "range_noise": RangeNoise, "imu_bias": ImuBias}
