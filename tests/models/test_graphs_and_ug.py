"""Graph building (any number of anchors, none at all) and the UG/ULSG step."""

from __future__ import annotations

import functools

import pytest
import roma
import torch

from nrio.graphs.builder import ANCHOR_TO_TAG, TAG_TO_BODY, anchors_per_item, build_graphs
from nrio.models.fusion import RangingOdometry
from nrio.models.uwb_gat import UWBGraphNet


def _inputs(B=3, M=2, A=5, seed=0, p_mask=0.8):
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(B, M, A, generator=g) < p_mask
    return {
        "anchors_w": torch.randn(B, A, 3, generator=g) * 3,
        "tags_b": torch.randn(B, M, 3, generator=g) * 0.2,
        "tag_valid": torch.ones(B, M, dtype=torch.bool),
        "n_center": torch.zeros(B, 3),
        "n_rot": torch.eye(3).expand(B, 3, 3).clone(),
        "ranges": (torch.rand(B, M, A, generator=g) * 5 + 0.5) * mask,
        "mask": mask,
        "uls_pos_w": torch.randn(B, 3, generator=g),
        "uls_valid": torch.ones(B, dtype=torch.bool),
        "uls_R_w": roma.random_rotmat(B),
        "planar": torch.zeros(B, dtype=torch.bool),
        "height": torch.zeros(B),
    }


def _model(use_ls=True, **kw):
    torch.manual_seed(0)
    net = functools.partial(UWBGraphNet, hidden=16, heads=2, layers=4)
    m = RangingOdometry(net, name="ulsg" if use_ls else "ug", use_ls=use_ls, **kw)
    # start from a non-trivial head so that outputs depend on the inputs
    torch.nn.init.normal_(m.measurement.net.head[-1].weight, std=0.1)
    return m


def _step(model, p0, R0, x):
    """(p_w, R_w, p_n, R_n) of one step from the pose (p0, R0)."""
    _, out = model.step(model.initial_state(p0, R0), x)
    return out["p_w"], out["R_w"], out["p_n"], out["R_n"]


def test_graph_structure_and_batching():
    x = _inputs(B=3, M=2, A=5)
    mask = x["mask"]
    g = build_graphs(
        x["anchors_w"], x["ranges"], mask, x["tags_b"], x["tag_valid"], torch.zeros(3, 4)
    )
    assert g["anchor"].x.shape == (int(mask.sum()), 4)
    assert g["tag"].x.shape == (6, 3) and g["body"].x.shape == (3, 4)
    a2t = g[ANCHOR_TO_TAG].edge_index
    # every measurement edge joins an anchor node to a tag of the same item
    assert torch.equal(g["anchor"].batch[a2t[0]], g["tag"].batch[a2t[1]])
    assert torch.equal(g[TAG_TO_BODY].edge_index[1], g["tag"].batch)
    assert torch.equal(anchors_per_item(g), mask.flatten(1).sum(-1))
    # the range feature sits on the right node
    b, m, a = mask.nonzero(as_tuple=True)
    assert torch.equal(g["anchor"].x[:, 3], x["ranges"][b, m, a])


@pytest.mark.parametrize("use_ls", [False, True])
@pytest.mark.parametrize("case", ["one_anchor", "no_range", "many_anchors"])
def test_step_cases(case, use_ls):
    A = 64 if case == "many_anchors" else 5
    x = _inputs(B=2, M=3, A=A)
    if case == "one_anchor":
        x["mask"] = torch.zeros_like(x["mask"])
        x["mask"][:, 0, 1] = True
    if case == "no_range":
        x["mask"] = torch.zeros_like(x["mask"])
        x["mask"][1, 0, 0] = True  # item 1 has one range, item 0 none
    x["ranges"] = x["ranges"] * x["mask"]
    model = _model(use_ls)
    p0 = torch.randn(2, 3)
    R0 = roma.random_rotmat(2)
    p, R, p_n, R_n = _step(model, p0, R0, x)
    assert torch.isfinite(p).all() and torch.isfinite(R).all()
    if case == "no_range":
        torch.testing.assert_close(p[0], p0[0])  # no range: the prior is carried forward
        torch.testing.assert_close(R[0], R0[0])
        assert not torch.allclose(p[1], p0[1])


def test_gradients_finite_through_a_rollout():
    model = _model(True, prior_residual=True, ls_rotation=True)
    B, K = 2, 5
    steps = [_inputs(B=B, seed=k) for k in range(K)]
    batch = {k: steps[0][k] for k in ("anchors_w", "tags_b", "tag_valid", "planar", "height")}
    for key in ("n_center", "n_rot", "ranges", "mask", "uls_pos_w", "uls_valid", "uls_R_w"):
        batch[key] = torch.stack([s[key] for s in steps], 1)
    batch["mask"][:, 2] = False  # a step without ranges in the middle
    batch["ranges"] = batch["ranges"] * batch["mask"]
    out = model.rollout(batch, model.initial_state(torch.zeros(B, 3), torch.eye(3).expand(B, 3, 3)))
    loss = (out["p_w"] ** 2).sum() + (out["R_n"] ** 2).sum()
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


def test_planar_output_stays_level_at_height():
    x = _inputs(B=2)
    x["planar"] = torch.ones(2, dtype=torch.bool)
    x["height"] = torch.tensor([0.5, 1.5])
    p, R, _, _ = _step(_model(False), torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3), x)
    torch.testing.assert_close(p[:, 2], x["height"])
    torch.testing.assert_close(R[:, 2], torch.tensor([[0.0, 0, 1], [0, 0, 1]]))


def test_untrained_model_returns_its_prior():
    torch.manual_seed(0)
    m = RangingOdometry(functools.partial(UWBGraphNet, hidden=16, heads=2), use_ls=True)
    x = _inputs(B=2)
    p0, R0 = torch.randn(2, 3), roma.random_rotmat(2)
    p, R, _, _ = _step(m, p0, R0, x)
    torch.testing.assert_close(p, p0)
    torch.testing.assert_close(R, R0)


def test_bad_width_rejected():
    with pytest.raises(ValueError, match="multiple"):
        UWBGraphNet(4, 3, 9, hidden=10, heads=4)


def test_nan_in_one_item_leaves_the_others_bit_identical():
    """No normalisation or message crosses graphs: a NaN range in item 0 cannot touch item 1."""
    model = _model(True, prior_residual=True, ls_rotation=True)
    x = _inputs(B=3, M=2, A=5, p_mask=1.0)
    p0, R0 = torch.randn(3, 3), roma.random_rotmat(3)
    ref = _step(model, p0, R0, x)
    bad = dict(x, ranges=x["ranges"].clone())
    bad["ranges"][0, 1, 2] = float("nan")
    out = _step(model, p0, R0, bad)
    for a, b in zip(ref, out, strict=True):
        assert torch.equal(a[1:], b[1:])
    assert not torch.isfinite(out[0][0]).all()  # the corrupted item itself is not hidden


def test_values_behind_the_mask_are_never_read():
    model = _model(True, prior_residual=True)
    x = _inputs(B=2, p_mask=0.6)
    p0, R0 = torch.randn(2, 3), roma.random_rotmat(2)
    ref = _step(model, p0, R0, x)
    junk = dict(
        x, ranges=torch.where(x["mask"], x["ranges"], torch.full_like(x["ranges"], float("nan")))
    )
    out = _step(model, p0, R0, junk)
    for a, b in zip(ref, out, strict=True):
        assert torch.equal(a, b)
