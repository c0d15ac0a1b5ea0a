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


class AnchorOutage:
    """Switch anchors off for a stretch of a window, as a power or network failure does.

    With probability ``p`` a window gets one outage of ``steps`` (min, max) consecutive steps
    during which each anchor is off with probability ``fraction``; with probability ``p_few``
    the outage holds a shorter stretch of ``few_steps`` in which each anchor is off with
    probability ``few_fraction`` (one or two anchors of the nine in range left). Random
    per-window dropout (`AnchorDropout`) never shows a network what a multi-second loss of
    half the anchors looks like, nor its end.
    """

    def __init__(
        self,
        p: float = 0.3,
        steps: tuple[int, int] = (20, 50),
        fraction: float = 0.5,
        p_few: float = 0.5,
        few_steps: tuple[int, int] = (5, 15),
        few_fraction: float = 0.85,
    ):
        for name, (lo, hi) in (("steps", steps), ("few_steps", few_steps)):
            if not 1 <= lo <= hi:
                raise ValueError(f"anchor_outage.{name} must be [min, max] with 1 <= min <= max")
        self.p, self.steps, self.fraction = p, tuple(steps), fraction
        self.p_few, self.few_steps, self.few_fraction = p_few, tuple(few_steps), few_fraction

    @staticmethod
    def _stretch(B, K, lo, hi, within, g):
        """[B, K] True on one random stretch of lo..hi steps inside ``within`` [B, 2]."""
        length = torch.randint(lo, hi + 1, (B,), generator=g)
        length = torch.minimum(length, within[:, 1] - within[:, 0])
        room = (within[:, 1] - within[:, 0] - length).clamp_min(0)
        start = within[:, 0] + (torch.rand(B, generator=g) * (room + 1)).long().clamp_max(room)
        k = torch.arange(K)[None]
        return (k >= start[:, None]) & (k < (start + length)[:, None]), start, length

    def __call__(
        self, batch: dict[str, Tensor], g: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        mask = batch["mask"]  # [B,K,M,A]
        B, K, M, A = mask.shape
        whole = torch.stack([torch.zeros(B, dtype=torch.long), torch.full((B,), K)], -1)
        on, start, length = self._stretch(B, K, *self.steps, whole, g)
        on &= (torch.rand(B, generator=g) < self.p)[:, None]
        off = on[:, :, None] & (torch.rand(B, 1, A, generator=g) < self.fraction)  # [B,K,A]
        few, _, _ = self._stretch(
            B, K, *self.few_steps, torch.stack([start, start + length], -1), g
        )
        few &= on & (torch.rand(B, generator=g) < self.p_few)[:, None]
        off |= few[:, :, None] & (torch.rand(B, 1, A, generator=g) < self.few_fraction)
        batch = dict(batch)
        batch["mask"] = mask & ~off[:, :, None, :]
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
AUGMENTATIONS = {
    "anchor_dropout": AnchorDropout,
    "anchor_outage": AnchorOutage,
    "range_noise": RangeNoise,
    "imu_bias": ImuBias,
}
