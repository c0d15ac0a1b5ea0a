"""The fast paths agree with the reference ones: the fused GAT layers with PyG's modules, the
Localizer's numpy ULS with the batched torch solver."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch_geometric.data import HeteroData

from nrio.data.synthetic import make_sequence
from nrio.graphs.builder import DenseGraphs, build_dense_graphs, build_graphs, build_padded_graphs
from nrio.lsq.uls import STATUS_OK, FrameSolver, solve_poses, solve_sequence
from nrio.models.uwb_gat import UWBGraphNet


def _graph(B=6, M=3, A=8, F=14, E=4, seed=0, builder=build_graphs):
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(B, M, A, generator=g) < 0.6
    mask[0] = False  # a graph without any anchor node
    mask[2, 1] = False  # a tag without anchors
    mask[:, :, 5] = False  # an anchor no tag measured (the dense layout drops its slot)
    tag_valid = torch.ones(B, M, dtype=torch.bool)
    tag_valid[1, 2] = False  # padding
    tag_valid[3] = False  # an item without tags
    return builder(
        torch.randn(B, A, 3, generator=g),
        torch.rand(B, M, A, generator=g) * 5,
        mask,
        torch.randn(B, M, 3, generator=g),
        tag_valid,
        torch.randn(B, F, generator=g),
        anchor_extra=torch.randn(B, M, A, E, generator=g),
    )


def _net(seed=0, **kw):
    torch.manual_seed(seed)
    net = UWBGraphNet(8, 3, 14, **kw)
    torch.nn.init.normal_(net.head[-1].weight)  # the zero-initialised head would hide errors
    return net


def test_sparse_graphs_run_the_pyg_modules():
    net = _net().eval()
    g = _graph()
    assert isinstance(g, HeteroData)
    with torch.no_grad():
        torch.testing.assert_close(net(g), net._forward_pyg(g), rtol=0, atol=0)


@pytest.mark.parametrize("hidden,heads,layers", [(64, 4, 4), (32, 1, 2), (48, 3, 3)])
def test_dense_gat_equals_pyg_forward(hidden, heads, layers):
    net = _net(hidden=hidden, heads=heads, layers=layers).eval()
    dense = _graph(builder=build_dense_graphs)
    assert isinstance(dense, DenseGraphs)
    seen = dense.measured.any(1)  # [B, A']: each item's measured anchors first
    assert dense.anchor_x.shape[2] == int(seen.sum(1).max()) <= 7  # anchor 5 never measured
    assert (seen.cummin(1).values == seen).all()
    with torch.no_grad():
        again = net(dense)  # the cached fused weights
        ref = net._forward_pyg(_graph())
        out = net(dense)
        # the same graphs: converted back, the PyG modules give the sparse layout's result
        torch.testing.assert_close(net._forward_pyg(dense.to_hetero()), ref, rtol=0, atol=0)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5 * ref.abs().max().item())
    torch.testing.assert_close(again, out, rtol=0, atol=0)


def test_padded_layout_keeps_every_anchor_and_equals_the_dense_one():
    """The layout of a compiled step: the anchor no tag measured stays, masked, and changes
    nothing."""
    net = _net().eval()
    padded, dense = _graph(builder=build_padded_graphs), _graph(builder=build_dense_graphs)
    assert padded.anchor_x.shape[2] == 8 and not padded.measured[..., 5].any()
    with torch.no_grad():
        ref = net(dense)
        out = net(padded)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5 * ref.abs().max().item())


def test_dense_gat_gradients_equal_pyg():
    net = _net().train()
    params = list(net.parameters())
    loss = net._forward_pyg(_graph(seed=1)).square().sum()
    ref = torch.autograd.grad(loss, params, allow_unused=True)
    loss = net(_graph(seed=1, builder=build_dense_graphs)).square().sum()
    dense = torch.autograd.grad(loss, params, allow_unused=True)
    for (name, p), a, b in zip(net.named_parameters(), ref, dense, strict=True):
        # parameters without effect on the output: no gradient / ~0 in either path
        a = torch.zeros_like(p) if a is None else a
        b = torch.zeros_like(p) if b is None else b
        scale = max(a.abs().max().item(), b.abs().max().item(), 1e-6)
        assert (a - b).abs().max().item() <= 1e-4 * scale + 1e-9, name


def test_dense_layout_cuts_each_item_to_its_own_anchors():
    """A batch spread over many anchors (each window its own 8 of 40): the dense graphs keep 8
    anchor slots per item, every one measured, and the network's output is PyG's."""
    net = _net().eval()
    g = torch.Generator().manual_seed(3)
    B, M, A = 4, 3, 40
    mask = torch.zeros(B, M, A, dtype=torch.bool)
    for b in range(B):
        mask[b, :, 8 * b : 8 * b + 8] = True
    mask[1, 0, 9] = False  # one range missing: its slot stays, masked
    args = (
        torch.randn(B, A, 3, generator=g),
        torch.rand(B, M, A, generator=g) * 5 * mask,
        mask,
        torch.randn(B, M, 3, generator=g),
        torch.ones(B, M, dtype=torch.bool),
        torch.randn(B, 14, generator=g),
    )
    kw = {"anchor_extra": torch.randn(B, M, A, 4, generator=g)}
    dense = build_dense_graphs(*args, **kw)
    assert dense.anchor_x.shape[2] == 8 and int(dense.measured.sum()) == int(mask.sum())
    with torch.no_grad():
        ref = net._forward_pyg(build_graphs(*args, **kw))
        torch.testing.assert_close(net._forward_pyg(dense.to_hetero()), ref, rtol=0, atol=0)
        torch.testing.assert_close(net(dense), ref, rtol=1e-5, atol=1e-5)


def test_dense_graphs_fall_back_to_pyg():
    """Where the fused layers do not apply (attention dropout), dense graphs run the PyG
    modules on their sparse form."""
    net = _net(dropout=0.5).train()
    dense = _graph(builder=build_dense_graphs)
    assert not net._fast_ok()
    torch.manual_seed(0)
    out = net(dense)
    torch.manual_seed(0)
    torch.testing.assert_close(out, net._forward_pyg(_graph()), rtol=0, atol=0)


def test_fused_gat_on_a_batch_without_anchor_nodes():
    net = _net().train()
    args = (
        torch.zeros(2, 8, 3),
        torch.zeros(2, 3, 8),
        torch.zeros(2, 3, 8, dtype=torch.bool),
        torch.randn(2, 3, 3),
        torch.ones(2, 3, dtype=torch.bool),
        torch.randn(2, 14),
    )
    kw = {"anchor_extra": torch.zeros(2, 3, 8, 4)}
    g0 = build_graphs(*args, **kw)
    assert g0["anchor"].x.shape[0] == 0
    dense = build_dense_graphs(*args, **kw)
    assert dense.anchor_x.shape[2] == 0
    torch.testing.assert_close(net(dense), net._forward_pyg(g0), rtol=1e-5, atol=1e-5)


def test_fused_cache_follows_parameter_updates():
    net = _net().eval()
    g, dense = _graph(), _graph(builder=build_dense_graphs)
    with torch.no_grad():
        net(dense)
        net.convs[0].convs[("anchor", "measures", "tag")].att_src.add_(0.5)
        torch.testing.assert_close(net(dense), net._forward_pyg(g), rtol=1e-5, atol=1e-4)


def test_fallbacks_to_pyg():
    net = _net(dropout=0.5).train()  # attention dropout: PyG's per-edge draws
    assert not net._fast_ok()
    net = _net(aggr="mean")
    assert not net._fast_ok()
    net = _net(fast=False)
    assert not net._fast_ok()


@pytest.mark.parametrize("planar", [True, False])
@pytest.mark.parametrize(
    "uls", [{"residual": "squared"}, {"residual": "range", "robust": "huber", "robust_scale": 0.2}]
)
def test_frame_uls_equals_solve_poses(planar, uls):
    seq = make_sequence(T=60, planar=planar, noise=0.03, seed=3, with_imu=False)
    res = solve_poses(
        torch.from_numpy(seq.ranges),
        torch.from_numpy(seq.mask),
        torch.from_numpy(seq.anchors_w),
        torch.from_numpy(seq.tags_b),
        planar=planar,
        height=seq.meta.height,
        **uls,
    )
    frame = FrameSolver(seq.anchors_w, seq.tags_b, planar=planar, height=seq.meta.height, **uls)
    for k in range(len(seq.t)):
        pose, status, _, _ = frame.solve_uls(np.where(seq.mask[k], seq.ranges[k], 0.0), seq.mask[k])
        ok = status == STATUS_OK
        assert ok == bool(res.valid[k])
        if ok:
            ref = res.poses[k].numpy()
            np.testing.assert_allclose(pose[:3], ref[:3], atol=1e-5)
            assert abs(abs(pose[3:] @ ref[3:]) - 1) < 1e-8


@pytest.mark.parametrize("side", [None, -1, 1])
@pytest.mark.parametrize("height", [3.0, 1.1, -1.0])
def test_frame_uls_resolves_mirror_images_as_solve_poses(side, height):
    """Coplanar anchors: the one-frame path makes the batched solver's mirror decisions."""
    anchors = np.array([[-3, -3, 1.0], [3, -3, 1.1], [3, 3, 1.0], [-3, 3, 0.9], [0, 4, 1.0]])
    seq = make_sequence(T=40, anchors=anchors, height=height, noise=0.02, seed=4)
    uls = {"residual": "squared", "side": side}
    res = solve_sequence(seq, **uls)
    frame = FrameSolver(seq.anchors_w, seq.tags_b, **uls)
    assert frame.setup.mirrored
    for k in range(len(seq.t)):
        pose, status, _, _ = frame.solve_uls(np.where(seq.mask[k], seq.ranges[k], 0.0), seq.mask[k])
        ok = status == STATUS_OK
        assert ok == bool(res.valid[k]), k
        if ok:
            np.testing.assert_allclose(pose[:3], res.poses[k, :3].numpy(), atol=1e-5)


@pytest.mark.parametrize("planar", [True, False])
def test_linear_init_equals_the_batched_one(planar):
    """The linear start alone (no iteration): the one-frame path gives the batched one's."""
    seq = make_sequence(T=30, planar=planar, noise=0.03, seed=5, with_imu=False)
    h = seq.meta.height
    kw = {"residual": "squared", "max_iters": 0}
    ref = solve_sequence(seq, **kw).poses.numpy()
    solver = FrameSolver(
        seq.anchors_w,
        seq.tags_b,
        planar=planar,
        height=h,
        robust=None,
        robust_scale=0.1,
        max_dop=100.0,
        **kw,
    )
    for k in range(len(seq.t)):
        pose = solver.solve_uls(seq.ranges[k], seq.mask[k])[0]
        np.testing.assert_allclose(pose[:3], ref[k, :3], atol=1e-6)
        assert abs(abs(pose[3:] @ ref[k, 3:]) - 1) < 1e-6
