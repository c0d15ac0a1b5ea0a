"""The ULS prior of augmented training windows is solved from the ranges the network reads."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
import torch

from datamodules.windows import WindowDataset, collate_windows
from nrio.data.synthetic import make_sequence
from nrio.lsq.uls import solve_sequence
from nrio.models.fusion import RangingOdometry
from nrio.models.uwb_gat import UWBGraphNet
from nrio.training.augment import AnchorDropout
from nrio.training.losses import CombinedLoss
from nrio.training.module import NRIOModule
from nrio.training.prepare import prepare_sequence, resolve_uls

ULS = {"residual": "squared", "max_residual": 1.0}


def _batch(seqs, window=8, stride=8):
    prepared = [prepare_sequence(s, ULS) for s in seqs]
    ds = WindowDataset(prepared, window, stride)
    return collate_windows([ds[i] for i in range(len(ds))])


def _drop_anchor(seq, frames, anchor):
    mask = seq.mask.copy()
    mask[frames, :, anchor] = False
    return dataclasses.replace(seq, mask=mask, ranges=np.where(mask, seq.ranges, 0.0))


@pytest.mark.parametrize("planar", [False, True])
def test_resolved_frames_match_the_offline_prior_of_the_same_ranges(planar):
    seqs = [make_sequence(T=32, planar=planar, noise=0.02, seed=s) for s in (0, 1)]
    batch = _batch(seqs)
    frames = torch.zeros(batch["mask"].shape[:2], dtype=torch.bool)
    frames[0, 2:6] = True  # window 0 of sequence 0, steps 2..5
    frames[5, :] = True  # window 1 of sequence 1
    batch["mask"][0, 2:6, :, 1] = False  # anchor 1 off
    batch["mask"][5, :, :, 0] = False
    batch["ranges"] = batch["ranges"] * batch["mask"]
    out = resolve_uls(batch, frames, ULS)
    want0 = solve_sequence(_drop_anchor(seqs[0], slice(2, 6), 1), **ULS)
    want1 = solve_sequence(_drop_anchor(seqs[1], slice(8, 16), 0), **ULS)
    torch.testing.assert_close(
        out["uls_pos_w"][0, 2:6].double(), want0.poses[2:6, :3], atol=1e-5, rtol=0
    )
    torch.testing.assert_close(
        out["uls_pos_w"][5].double(), want1.poses[8:16, :3], atol=1e-5, rtol=0
    )
    assert torch.equal(out["uls_valid"][5], want1.valid[8:16])
    # The frames not flagged keep the prior solved from the full ranges, bit for bit.
    keep = ~frames
    for k in ("uls_pos_w", "uls_R_w", "uls_valid"):
        assert torch.equal(out[k][keep], batch[k][keep])
    # ... and it differs where an anchor went missing (the prior did see it).
    assert (out["uls_pos_w"][0, 2:6] - batch["uls_pos_w"][0, 2:6]).abs().max() > 1e-4


def test_frames_with_too_few_ranges_become_invalid():
    batch = _batch([make_sequence(T=16, noise=0.01)])
    assert bool(batch["uls_valid"].all())
    frames = torch.zeros(batch["mask"].shape[:2], dtype=torch.bool)
    frames[0, 3] = True
    batch["mask"][0, 3, :, 1:] = False  # one anchor left
    out = resolve_uls(batch, frames, ULS)
    assert not bool(out["uls_valid"][0, 3])
    assert int(out["uls_valid"].sum()) == out["uls_valid"].numel() - 1


def _module(use_ls: bool, resolve: bool):
    net = functools.partial(UWBGraphNet, hidden=8, heads=1, layers=1)
    model = RangingOdometry(net, name="ulsg" if use_ls else "ug", use_ls=use_ls)
    return NRIOModule(
        model,
        CombinedLoss(),
        torch.optim.Adam,
        augment=[AnchorDropout(p=0.5, p_measurement=0.0)],
        resolve_augmented_uls=resolve,
        config={"prior_uls": ULS},
    )


@pytest.mark.parametrize("use_ls", [True, False])
def test_module_solves_again_what_the_variant_reads(use_ls):
    batch = _batch([make_sequence(T=48, noise=0.02)])
    torch.manual_seed(0)
    out = _module(use_ls, resolve=True).augmented(batch)
    changed = (out["mask"] != batch["mask"]).flatten(2).any(-1)
    assert bool(changed.any())
    moved = (out["uls_pos_w"] - batch["uls_pos_w"]).abs().amax(-1) > 1e-6
    assert not bool((moved & ~changed).any())  # only changed steps move
    if use_ls:
        assert bool(moved[:, 1:].any())
    else:  # UG reads the prior only at a window's start
        assert not bool(moved[:, 1:].any()) and bool(moved[:, 0].any())
    torch.manual_seed(0)
    off = _module(use_ls, resolve=False).augmented(batch)
    assert torch.equal(off["mask"], out["mask"])
    assert torch.equal(off["uls_pos_w"], batch["uls_pos_w"])
