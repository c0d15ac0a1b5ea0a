"""UG: the heterogeneous graph-attention UWB network (MLP encoders + GAT layers + pose head)."""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch_geometric.data import HeteroData
from torch_geometric.nn import GATConv, HeteroConv

from nrio.graphs.builder import EDGE_TYPES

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
    ):
        super().__init__()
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
        self.head = mlp([hidden + body_dim, hidden, hidden, 6])
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, graph: HeteroData) -> Tensor:
        """Returns [B, 6]: translation correction (3) and rotation-vector correction (3) in N."""
        x = {t: self.encoders[t](graph[t].x) for t in NODE_TYPES}
        edges = {et: graph[et].edge_index for et in EDGE_TYPES}
        for conv, norms in zip(self.convs, self.norms, strict=True):
            out = conv(x, edges)
            x = {t: norms[t](x[t] + self.act(out[t])) if t in out else x[t] for t in NODE_TYPES}
        return self.head(torch.cat([x["body"], graph["body"].x], dim=-1))
