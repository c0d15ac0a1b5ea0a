"""``module.compile``: the training windows' step through `torch.compile`.

What it must do: the compiled step (in the ``padded`` graph layout) gives the eager step's loss
and gradients to float rounding, it is compiled once and reused by every step of a window, and
validation windows run eagerly. The tests trace with the ``aot_eager`` backend (dynamo and
autograd's tracing, no C++ code generation): what inductor adds is kernels, not semantics, and
its speed is measured on the outdoor scene (docs/training.md, Compiling), not here.
"""

from __future__ import annotations

import functools

import pytest
import torch

from nrio.models.fusion import RangingOdometry
from nrio.models.inertial import InertialNet
from nrio.models.uwb_gat import UWBGraphNet
from nrio.sim.generate import Simulator, load_scene_config
from nrio.training.losses import CombinedLoss
from nrio.training.module import NRIOModule
from nrio.training.prepare import prepare_sequence


@pytest.fixture(scope="module")
def batch():
    cfg = load_scene_config("outdoor", {"splits": {"test": {"count": 1, "duration": 2.0}}})
    seq = Simulator(cfg, seed=1).sequence("test", 0).sequence
    prep = {k: v.double() if v.is_floating_point() else v for k, v in prepare_sequence(seq).items()}
    # two windows of 12 steps, one with an anchor that no tag measures (padded, not dropped)
    win = {k: torch.stack([v[:12], v[12:24]]) for k, v in prep.items() if v.dim() and len(v) > 24}
    static = {k: v[None].expand(2, *v.shape).clone() for k, v in prep.items() if k not in win}
    win["mask"][1, ..., 0] = False
    return {**win, **static}


def _module(compile_: bool) -> NRIOModule:
    torch.manual_seed(0)
    net = functools.partial(UWBGraphNet, hidden=16, heads=2, layers=2)
    ir = functools.partial(InertialNet, feat_dim=4, channels=8, hidden=16)
    model = RangingOdometry(
        net, name="ir_ulsg", inertial=ir, use_ls=True, correction_gain="learned"
    )
    torch.nn.init.normal_(model.measurement.net.head[-1].weight, std=0.1)  # not the zero init
    return NRIOModule(
        model,
        CombinedLoss(rot_weight=0.3),
        functools.partial(torch.optim.AdamW, lr=1e-3),
        compile=compile_,
        compile_backend="aot_eager",
    ).double()  # float64: the comparison sees the compiled graph, not float32 rounding


def _loss_and_grads(module, batch):
    torch.manual_seed(1)  # the same noisy starts
    _, losses = module._forward_loss(batch, train=True)
    losses["loss"].backward()
    return losses["loss"].detach(), [
        p.grad.clone() for p in module.parameters() if p.grad is not None
    ]


def test_the_compiled_step_gives_the_eager_loss_and_gradients(batch):
    torch._dynamo.reset()
    eager, compiled = _module(False), _module(True)
    loss, grads = _loss_and_grads(eager, batch)
    torch._dynamo.utils.counters.clear()
    loss_c, grads_c = _loss_and_grads(compiled, batch)
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    # traced (pieces between the GRU's graph breaks), not once per step of the 12
    assert 1 <= graphs < 12
    assert compiled.training_step_fn() is compiled.training_step_fn()  # built once
    assert eager.training_step_fn() is None
    torch.testing.assert_close(loss_c, loss, rtol=1e-10, atol=0)
    assert len(grads_c) == len(grads)
    for g_c, g in zip(grads_c, grads, strict=True):
        torch.testing.assert_close(g_c, g, rtol=1e-8, atol=1e-12)


def test_validation_windows_run_eagerly(batch, monkeypatch):
    module = _module(True)
    monkeypatch.setattr(module, "training_step_fn", lambda: pytest.fail("compiled in validation"))
    out, losses = module._forward_loss(batch, train=False)
    assert torch.isfinite(losses["loss"]) and out["p_w"].shape == batch["gt_p_w"].shape


def test_compacted_anchors_keep_every_estimate(batch):
    """Six anchors no range measures, in front of the measured ones: cut away, in any layout."""
    pad = 6
    wide = dict(batch)
    far = torch.randn(2, pad, 3, dtype=batch["anchors_w"].dtype) * 50
    wide["anchors_w"] = torch.cat([far, batch["anchors_w"]], 1)
    K, M = batch["mask"].shape[1:3]
    wide["ranges"] = torch.cat([torch.rand(2, K, M, pad).double() * 9, batch["ranges"]], 3)
    wide["mask"] = torch.cat([torch.zeros(2, K, M, pad, dtype=torch.bool), batch["mask"]], 3)
    cut = RangingOdometry.compact_anchors(wide)
    assert cut["anchors_w"].shape[1] == 4 and cut["mask"].shape[-1] == 4
    for b in range(2):  # each window's measured anchors first, in their order
        seen = batch["mask"][b].flatten(0, 1).any(0)
        n = int(seen.sum())
        assert n == (4 if b == 0 else 3)  # the fixture's window 1 never measures anchor 0
        torch.testing.assert_close(cut["anchors_w"][b, :n], batch["anchors_w"][b, seen])
        torch.testing.assert_close(cut["ranges"][b, ..., :n], batch["ranges"][b, ..., seen])
        assert cut["mask"][b, ..., :n].sum() == batch["mask"][b].sum()
        assert not cut["mask"][b, ..., n:].any()
    assert RangingOdometry.compact_anchors(batch) is batch  # nothing to cut
    model = _module(False).model.eval()
    start = _module(False).initial_state(batch, train=False)
    with torch.no_grad():
        ref = model.rollout(wide, dict(start))["p_w"]
        for layout in ("padded", "dense", "sparse"):
            step = functools.partial(model.step, layout=layout)
            out = model.rollout(cut, dict(start), step=step)["p_w"]
            torch.testing.assert_close(out, ref, rtol=1e-9, atol=1e-9)
