"""Heterogeneous UWB graphs, built vectorized for a batch of time steps.

One graph per (window, step) item of a batch, all in one `HeteroData`:
- an **anchor** node per valid tag-anchor measurement: the anchor's position in N and the range
  (an anchor seen by several tags is duplicated, as in the paper);
- a **tag** node per tag: its lever arm in B;
- a **body** node: the pose prior in N and whatever the model variant adds (ULS x, y in N,
  inertial features).
Edges only carry connectivity: anchor -> tag (the measurement), tag -> body, and their reverses so
that every node type receives messages in `HeteroConv`. Missing measurements simply have no
node; a graph may have no anchor node at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

ANCHOR_TO_TAG = ("anchor", "measures", "tag")
TAG_TO_ANCHOR = ("tag", "measured_by", "anchor")
TAG_TO_BODY = ("tag", "part_of", "body")
BODY_TO_TAG = ("body", "has", "tag")
EDGE_TYPES = (ANCHOR_TO_TAG, TAG_TO_ANCHOR, TAG_TO_BODY, BODY_TO_TAG)


def build_graphs(
    anchors_n: Tensor,
    ranges: Tensor,
    mask: Tensor,
    tags_b: Tensor,
    tag_valid: Tensor,
    body_x: Tensor,
    anchor_extra: Tensor | None = None,
) -> HeteroData:
    """One batched heterogeneous graph for B items.

    Args:
        anchors_n: [B, A, 3] anchor positions in each item's N.
        ranges: [B, M, A] ranges (m); only entries with ``mask`` are used.
        mask: [B, M, A] bool, valid measurements (False for padding too).
        tags_b: [B, M, 3] tag lever arms in B.
        tag_valid: [B, M] bool, real tags (False for padding).
        body_x: [B, F] body features.
        anchor_extra: optional [B, M, A, E] extra per-measurement features.

    Returns:
        HeteroData with ``x`` per node type, the four edge types, and ``anchor.batch``,
        ``tag.batch`` (item index of each node) and ``num_items``.
    """
    anchor_x = _anchor_features(anchors_n, ranges, anchor_extra)
    return _hetero(anchor_x, mask, tags_b, tag_valid, body_x)


def _anchor_features(anchors_n: Tensor, ranges: Tensor, extra: Tensor | None) -> Tensor:
    """[B, M, A, 4 (+E)]: every (tag, anchor) pair's anchor node features."""
    B, M, A = ranges.shape
    x = torch.cat([anchors_n[:, None].expand(B, M, A, 3), ranges[..., None]], dim=-1)
    return x if extra is None else torch.cat([x, extra], dim=-1)


def _hetero(
    anchor_x: Tensor, mask: Tensor, tags_b: Tensor, tag_valid: Tensor, body_x: Tensor
) -> HeteroData:
    B, M, A = mask.shape
    mask = mask & tag_valid[:, :, None]
    b, m, a = mask.nonzero(as_tuple=True)  # one anchor node per valid measurement
    x_anchor = anchor_x[b, m, a]
    # Tag nodes are numbered item-major among the real tags.
    tag_index = torch.full((B, M), -1, dtype=torch.long, device=mask.device)
    tb, tm = tag_valid.nonzero(as_tuple=True)
    tag_index[tb, tm] = torch.arange(len(tb), device=mask.device)
    anchor_ids = torch.arange(len(b), device=mask.device)
    a2t = torch.stack([anchor_ids, tag_index[b, m]])
    t2b = torch.stack([tag_index[tb, tm], tb])

    data = HeteroData()
    data["anchor"].x = x_anchor
    data["anchor"].batch = b
    data["tag"].x = tags_b[tb, tm]
    data["tag"].batch = tb
    data["body"].x = body_x
    data["body"].batch = torch.arange(B, device=mask.device)
    data[ANCHOR_TO_TAG].edge_index = a2t
    data[TAG_TO_ANCHOR].edge_index = a2t.flip(0)
    data[TAG_TO_BODY].edge_index = t2b
    data[BODY_TO_TAG].edge_index = t2b.flip(0)
    data.num_items = B
    return data


@dataclass
class DenseGraphs:
    """The graphs of `build_graphs` as padded tensors: a slot for every (item, tag, anchor).

    The same graphs: the anchor node of slot (b, m, a) exists where ``measured`` is True (its
    features elsewhere are finite filler that no attention reads), tag m of item b where
    ``tag_valid``. `UWBGraphNet` runs its layers on these with masked softmaxes (no gather,
    scatter or index bookkeeping: what a batch-1 online step is mostly made of otherwise);
    `to_hetero` gives the sparse `HeteroData` for the PyG modules.

    Attributes:
        anchor_x: [B, M, A', F] anchor node features (A' <= A: per item, the anchors some tag
            measured come first, in their order, and the axis keeps the most any item has).
        measured: [B, M, A'] bool.
        tag_x: [B, M, 3] tag lever arms in B.
        tag_valid: [B, M] bool.
        body_x: [B, F_body].
    """

    anchor_x: Tensor
    measured: Tensor
    tag_x: Tensor
    tag_valid: Tensor
    body_x: Tensor

    def to_hetero(self) -> HeteroData:
        return _hetero(self.anchor_x, self.measured, self.tag_x, self.tag_valid, self.body_x)


def build_dense_graphs(
    anchors_n: Tensor,
    ranges: Tensor,
    mask: Tensor,
    tags_b: Tensor,
    tag_valid: Tensor,
    body_x: Tensor,
    anchor_extra: Tensor | None = None,
) -> DenseGraphs:
    """`build_graphs` (same arguments) as `DenseGraphs`, each item's anchor axis cut to the
    anchors its tags measured: a batch of windows spread along a long tunnel measures 10 of its
    36 anchors per item, and the padding would otherwise be most of the work."""
    measured = mask & tag_valid[:, :, None]
    seen = measured.any(1)  # [B, A]
    B, M, A = measured.shape
    width = int(seen.sum(1).max()) if B else 0
    if width < A:
        order = torch.argsort((~seen).to(torch.uint8), dim=1, stable=True)[:, :width]  # [B, A']
        anchors_n = anchors_n.gather(1, order[..., None].expand(-1, -1, 3))
        idx = order[:, None].expand(-1, M, -1)
        ranges, measured = ranges.gather(2, idx), measured.gather(2, idx)
        if anchor_extra is not None:
            idx = idx[..., None].expand(-1, -1, -1, anchor_extra.shape[-1])
            anchor_extra = anchor_extra.gather(2, idx)
    return build_padded_graphs(anchors_n, ranges, measured, tags_b, tag_valid, body_x, anchor_extra)


def build_padded_graphs(
    anchors_n: Tensor,
    ranges: Tensor,
    mask: Tensor,
    tags_b: Tensor,
    tag_valid: Tensor,
    body_x: Tensor,
    anchor_extra: Tensor | None = None,
) -> DenseGraphs:
    """`build_dense_graphs` (same arguments) over every padded anchor, the anchors no tag
    measures left in, masked: shapes that depend on the input's shapes alone, never on which
    ranges are measured (no data-dependent branch or index), as `torch.compile` needs
    (``module.compile``). The same outputs as the dense layout to float rounding."""
    return DenseGraphs(
        _anchor_features(anchors_n, ranges, anchor_extra),
        mask & tag_valid[:, :, None],
        tags_b,
        tag_valid,
        body_x,
    )


def anchors_per_item(graph: HeteroData) -> Tensor:
    """Number of anchor nodes (valid measurements) of each item [B]."""
    return torch.bincount(graph["anchor"].batch, minlength=graph.num_items)
