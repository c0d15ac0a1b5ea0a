"""The training augmentations: they only remove or perturb what the batch holds."""

from __future__ import annotations

import pytest
import torch

from nrio.training.augment import AnchorDropout, AnchorOutage, ImuBias, RangeNoise


def _batch(B=64, K=64, M=4, A=9, seed=0):
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(B, K, M, A, generator=g) < 0.9
    ranges = (1 + 20 * torch.rand(B, K, M, A, generator=g)) * mask
    return {"mask": mask, "ranges": ranges}


def test_anchor_outage_is_one_contiguous_stretch_of_whole_anchors():
    b = _batch()
    out = AnchorOutage(p=1.0, steps=(20, 30), fraction=0.5, p_few=0.0)(
        b, torch.Generator().manual_seed(1)
    )
    removed = b["mask"] & ~out["mask"]
    assert not (out["mask"] & ~b["mask"]).any()  # never adds a measurement
    assert torch.equal(out["ranges"], b["ranges"] * out["mask"])
    # off anchors are off for every tag; the affected steps form one stretch of 20-30 steps
    off = (~out["mask"] & b["mask"]).any(2)  # [B,K,A]
    steps = off.any(-1)  # [B,K]
    for i in range(len(steps)):
        k = steps[i].nonzero()[:, 0]
        assert len(k) <= 30 and (len(k) == 0 or k.max() - k.min() + 1 == len(k))
        anchors = off[i].any(0)
        on_stretch = b["mask"][i][k][:, :, anchors]
        assert not (out["mask"][i][k][:, :, anchors] & on_stretch).any()
    frac = off.any(1).float().mean()  # share of anchors switched off per window
    assert 0.4 < frac < 0.6
    assert removed.any()


def test_anchor_outage_few_anchor_moment_and_probability():
    b = _batch(B=400)
    aug = AnchorOutage(p=0.3, steps=(20, 50), fraction=0.5, p_few=1.0, few_fraction=0.85)
    out = aug(b, torch.Generator().manual_seed(2))
    hit = (b["mask"] & ~out["mask"]).flatten(1).any(1).float().mean()
    assert 0.2 < hit < 0.4  # about p of the windows
    in_range = out["mask"].any(2).sum(-1)  # [B,K] anchors left per step
    hit_rows = (b["mask"] & ~out["mask"]).flatten(1).any(1)
    assert (in_range[hit_rows].amin(1) <= 2).float().mean() > 0.8  # the 1-2 anchor moments


def test_anchor_outage_rejects_bad_stretches():
    with pytest.raises(ValueError, match="anchor_outage.steps"):
        AnchorOutage(steps=(0, 3))
    with pytest.raises(ValueError, match="anchor_outage.few_steps"):
        AnchorOutage(few_steps=(5, 2))


@pytest.mark.parametrize("aug", [AnchorDropout(0.3, 0.1), RangeNoise(0.05)])
def test_augmentations_never_add_measurements(aug):
    b = _batch()
    out = aug(b, torch.Generator().manual_seed(3))
    assert not (out["mask"] & ~b["mask"]).any()
    assert (out["ranges"][~out["mask"]] == 0).all()


def test_imu_bias_is_constant_per_window_and_masked():
    B, K, S = 8, 5, 7
    imu = torch.zeros(B, K, S, 6)
    imu_mask = torch.rand(B, K, S) < 0.8
    out = ImuBias(0.1, 0.01)({"imu": imu, "imu_mask": imu_mask}, torch.Generator().manual_seed(4))
    diff = out["imu"] - imu
    assert (diff[~imu_mask] == 0).all()
    for b in range(B):
        d = diff[b][imu_mask[b]]
        assert (d == d[0]).all() and (d[0] != 0).any()
