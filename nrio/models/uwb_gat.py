"""UG: the heterogeneous graph-attention UWB network (MLP encoders + GAT layers + pose head)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.data import HeteroData
from torch_geometric.nn import GATConv, HeteroConv

from nrio.graphs.builder import EDGE_TYPES, DenseGraphs

NODE_TYPES = ("anchor", "tag", "body")


def mlp(sizes: list[int], act: type[nn.Module] = nn.ELU, last_act: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2 or last_act:
            layers.append(act())
    return nn.Sequential(*layers)


class UWBGraphNet(nn.Module):
    """Per-type MLP encoders, ``layers`` HeteroConv layers of GATConv, an MLP head on the body.

    Each GAT layer is residual with a per-node LayerNorm (never a normalisation across the
    graphs of a batch, so one graph's values cannot leak into another's). The head regresses a
    correction of the body prior: a translation (m) and a rotation vector (rad) in N; its last
    layer starts at zero, so an untrained network returns its prior.

    Args:
        anchor_dim, tag_dim, body_dim: input feature sizes of the node types.
        hidden: width of every node embedding.
        layers: number of GAT layers (the paper: 4).
        heads: attention heads per GATConv (concatenated to ``hidden``).
        dropout: attention dropout.
        aggr: how HeteroConv merges the messages of different edge types into one node type.
        fast: compute the layers with the fused path (`_forward_dense`) on `DenseGraphs`;
            False always runs the PyG modules, as do sparse graphs (`HeteroData`). Both use the
            same parameters and agree to float rounding (tests/models/test_fast_paths.py).
        out_dim: the head's outputs: 6 (the correction), or more for a variant that reads extra
            ones after them (`RangingOdometry`'s learned gain: 3 log-variances).

    The fused path: every anchor node has one tag and every tag one body, so the tag -> anchor
    and body -> tag attentions are softmaxes over a single edge (exactly 1): those messages are
    the source's projection. The two real attentions (anchor -> tag, tag -> body) are masked
    softmaxes over a tag's anchors and an item's tags. The attention vectors are folded into
    the projection weights and all projections of one node type are one matmul per layer (the
    fused weights are cached while gradients are off).
    """

    def __init__(
        self,
        anchor_dim: int,
        tag_dim: int,
        body_dim: int,
        hidden: int = 64,
        layers: int = 4,
        heads: int = 4,
        dropout: float = 0.0,
        aggr: str = "sum",
        fast: bool = True,
        out_dim: int = 6,
    ):
        super().__init__()
        self.hidden, self.heads, self.dropout, self.aggr = hidden, heads, dropout, aggr
        self.fast = fast
        self._plan_cache: tuple[tuple, list] | None = None
        self._plan_params: list[Tensor] | None = None
        if hidden % heads:
            raise ValueError(f"hidden ({hidden}) must be a multiple of heads ({heads})")
        dims = {"anchor": anchor_dim, "tag": tag_dim, "body": body_dim}
        self.encoders = nn.ModuleDict(
            {t: mlp([dims[t], hidden, hidden], last_act=True) for t in NODE_TYPES}
        )
        self.convs = nn.ModuleList(
            HeteroConv(
                {
                    et: GATConv(
                        (hidden, hidden),
                        hidden // heads,
                        heads=heads,
                        dropout=dropout,
                        add_self_loops=False,
                    )
                    for et in EDGE_TYPES
                },
                aggr=aggr,
            )
            for _ in range(layers)
        )
        self.norms = nn.ModuleList(
            nn.ModuleDict({t: nn.LayerNorm(hidden) for t in NODE_TYPES}) for _ in range(layers)
        )
        self.act = nn.ELU()
        if out_dim < 6:
            raise ValueError(f"out_dim must be >= 6 (a translation and a rotation), not {out_dim}")
        self.head = mlp([hidden + body_dim, hidden, hidden, out_dim])
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, graph: HeteroData | DenseGraphs) -> Tensor:
        """Returns [B, out_dim]: translation (3) and rotation-vector (3) corrections in N,
        then any extra outputs."""
        if isinstance(graph, DenseGraphs):
            if self._fast_ok():
                return self._forward_dense(graph)
            graph = graph.to_hetero()
        return self._forward_pyg(graph)

    def _forward_pyg(self, graph: HeteroData) -> Tensor:
        x = {t: self.encoders[t](graph[t].x) for t in NODE_TYPES}
        edges = {et: graph[et].edge_index for et in EDGE_TYPES}
        for conv, norms in zip(self.convs, self.norms, strict=True):
            out = conv(x, edges)
            x = {t: norms[t](x[t] + self.act(out[t])) if t in out else x[t] for t in NODE_TYPES}
        return self.head(torch.cat([x["body"], graph["body"].x], dim=-1))

    # ---------------------------------------------------------------------- fused path
    def _fast_ok(self) -> bool:
        return (
            self.fast
            and self.aggr == "sum"
            and not (self.training and self.dropout > 0)  # PyG's dropout draws per edge
        )

    def _plans(self) -> list[dict]:
        """Per layer, the fused projection weights of `_fuse` (cached while gradients are off,
        until a parameter changes)."""
        if torch.is_grad_enabled():
            self._plan_cache = None
            return [self._fuse(conv) for conv in self.convs]
        if self._plan_params is None:
            self._plan_params = list(self.convs.parameters())
        key = tuple((p.data_ptr(), p._version) for p in self._plan_params)
        if self._plan_cache is None or self._plan_cache[0] != key:
            self._plan_cache = (key, [self._fuse(conv) for conv in self.convs])
        return self._plan_cache[1]

    def _fuse(self, conv: HeteroConv) -> dict:
        """One layer's projections per node type as one ``x @ W + bias`` each, the attention
        vectors folded into the weights and the single-edge messages' biases into the bias:
        the tag's carries tag -> anchor's, the body's the two biases every tag's update adds
        (anchor -> tag's, whose softmax may be empty, and body -> tag's)."""
        H, hid = self.heads, self.hidden
        a2t, t2a, t2b, b2t = (conv.convs[et] for et in EDGE_TYPES)

        def fold(lin: nn.Module, att: Tensor) -> Tensor:  # [H, in]: att_h . (W x)_h
            W = lin.weight
            return (att.reshape(H, -1, 1) * W.reshape(H, -1, W.shape[-1])).sum(1)

        # anchor: [a2t source projection | a2t source attention]
        anchor = torch.cat([a2t.lin_src.weight, fold(a2t.lin_src, a2t.att_src)])
        # tag: [t2a source | t2b source | t2b source attention | a2t target attention]
        tag = torch.cat(
            [
                t2a.lin_src.weight,
                t2b.lin_src.weight,
                fold(t2b.lin_src, t2b.att_src),
                fold(a2t.lin_dst, a2t.att_dst),
            ]
        )
        # body: [b2t source | t2b target attention]
        body = torch.cat([b2t.lin_src.weight, fold(t2b.lin_dst, t2b.att_dst)])
        return {
            "convs": (a2t, t2b),
            "anchor_t": anchor.t(),
            "tag_t": tag.t(),
            "body_t": body.t(),
            "tag_bias": F.pad(t2a.bias, (0, tag.shape[0] - hid)),
            "body_bias": F.pad(a2t.bias + b2t.bias, (0, body.shape[0] - hid)),
        }

    def _forward_dense(self, g: DenseGraphs) -> Tensor:
        """The fused layers on padded tensors: masked softmaxes over the anchors of a tag and
        over the tags of an item; node embeddings are kept as 2-D matrices (one matmul per node
        type and layer, the biases folded in). The last layer's anchor and tag updates reach no
        output and are skipped: the parameters only they read get no gradient here (PyG's
        path gives them ~1e-16 or none); their values never change an output."""
        hid, H = self.hidden, self.heads
        d = hid // H
        B, M, A = g.measured.shape
        x_a = _run_mlp(self.encoders["anchor"], g.anchor_x.reshape(B * M * A, g.anchor_x.shape[-1]))
        x_t = _run_mlp(self.encoders["tag"], g.tag_x.reshape(B * M, g.tag_x.shape[-1]))
        x_b = _run_mlp(self.encoders["body"], g.body_x)
        # edges that exist: 1 / 0 weights and 0 / -1e30 logit offsets
        keep_a = g.measured[..., None].to(x_a.dtype)  # [B,M,A,1]
        keep_t = g.tag_valid[..., None].to(x_a.dtype)  # [B,M,1]
        off_a, off_t = (keep_a - 1) * 1e30, (keep_t - 1) * 1e30
        plans = self._plans()
        for i, (norms, plan) in enumerate(zip(self.norms, plans, strict=True)):
            a2t, t2b = plan["convs"]
            pt = torch.addmm(plan["tag_bias"], x_t, plan["tag_t"]).view(B, M, 2 * hid + 2 * H)
            msg_a, v_t, s_t, dst_a = pt.split([hid, hid, H, H], -1)
            msg_b, dst_t = torch.addmm(plan["body_bias"], x_b, plan["body_t"]).split([hid, H], -1)
            # body <- its tags (attention over M)
            e = F.leaky_relu(s_t + dst_t[:, None], t2b.negative_slope) + off_t
            alpha = torch.softmax(e, dim=1) * keep_t  # [B,M,H]
            out_b = (alpha[..., None] * v_t.view(B, M, H, d)).sum(1).view(B, hid) + t2b.bias
            # (the tag update below reads msg_b, projected from x_b before this update)
            x_b = _layer_norm(norms["body"], x_b + F.elu(out_b))
            if i == len(plans) - 1:  # the last layer's anchor and tag updates reach no output
                break
            # tag <- its anchors (attention over A) + its body (a single edge)
            v_a, s_a = torch.mm(x_a, plan["anchor_t"]).view(B, M, A, hid + H).split([hid, H], -1)
            e = F.leaky_relu(s_a + dst_a[:, :, None], a2t.negative_slope) + off_a
            alpha = torch.softmax(e, dim=2) * keep_a  # [B,M,A,H]
            out_t = (alpha[..., None] * v_a.view(B, M, A, H, d)).sum(2).view(B, M, hid)
            out_t = out_t + msg_b[:, None]
            # anchor <- its tag (a single edge: the softmax is 1)
            x_a = x_a.view(B, M, A, hid) + F.elu(msg_a)[:, :, None]
            x_a = _layer_norm(norms["anchor"], x_a).view(B * M * A, hid)
            x_t = _layer_norm(norms["tag"], x_t + F.elu(out_t).view(B * M, hid))
        return _run_mlp(self.head, torch.cat([x_b, g.body_x], dim=-1))


def _run_mlp(seq: nn.Sequential, x: Tensor) -> Tensor:
    """``seq(x)`` without the per-module call overhead (Linear and ELU layers)."""
    for layer in seq:
        if type(layer) is nn.Linear:
            x = F.linear(x, layer.weight, layer.bias)
        elif type(layer) is nn.ELU and layer.alpha == 1.0:
            x = F.elu(x)
        else:
            x = layer(x)
    return x


def _layer_norm(norm: nn.LayerNorm, x: Tensor) -> Tensor:
    return F.layer_norm(x, norm.normalized_shape, norm.weight, norm.bias, norm.eps)
