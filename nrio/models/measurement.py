"""The graph network as a measurement source: the prior and a step's ranges -> a pose correction.

`GraphMeasurement` builds the step's heterogeneous graphs in the nominal frame N (anchor nodes:
anchor position and range, optionally the residual at the prior; tag nodes: lever arms; the
body node: the prior, optionally the ULS pose, one Gauss-Newton update of the prior, the
inertial features and the prior's variance) and runs the graph network on them. What comes out
is a `Measurement`: a translation and a rotation to apply to the prior, in N, and (for the
learned gain of `nrio.models.fusion.RangingOdometry`) the network's variance of its translation.
How much of it is applied is the filter's business.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor, nn

from nrio.geometry.nominal import points_w_to_n, rotations_w_to_n
from nrio.geometry.rotations import rotmat_to_6d
from nrio.graphs.builder import build_dense_graphs, build_graphs, build_padded_graphs

GRAPH_BUILDERS = {
    "dense": build_dense_graphs,
    "padded": build_padded_graphs,
    "sparse": build_graphs,
}
ANCHOR_DIM, TAG_DIM, POSE_DIM = 4, 3, 9  # anchor (xyz in N, range), tag (xyz in B), pose (xyz, 6-D)


class Measurement(NamedTuple):
    """One step's measurement of the pose, in N."""

    translation: Tensor  # [B,3] m, to add to the prior's position
    rotation: Tensor  # [B,3] rotation vector, applied as R_n @ exp(rotation)
    variance: Tensor | None  # [B,3] m^2 per axis of the translation (learned gain), else None
    has_ranges: Tensor  # [B,1] bool: steps without any range measure nothing


class GraphMeasurement(nn.Module):
    """Args:
    graph_net: a callable (anchor_dim, tag_dim, body_dim[, out_dim]) -> nn.Module (a Hydra
        partial of `nrio.models.uwb_gat.UWBGraphNet`).
    feat_dim: width of the extra body-node features the filter passes (the IMU network's).
    with_variance: the network also outputs the log-variance of its translation (three more
        head outputs, in ``residual_scale`` units) and the body node reads the prior's
        variance (the learned gain).
    use_ls: add the ULS x, y in N, its offset from the prior and its validity to the body node
        (ULSG).
    ls_rotation: with ``use_ls``, also add the ULS orientation in N (6-D); the paper gives the
        network the ULS x, y only, which leaves the heading to drift on long online runs.
    prior_residual: add to each anchor node the measured range minus the one predicted from
        the prior, and the unit vector from the anchor to the prior's tag position.
    prior_gn_step: add to the body node the position step of one Gauss-Newton (Kalman)
        update of the prior by this step's ranges, ``(J^T W J + Lambda)^-1 J^T W r`` (J the
        anchor-to-tag unit vectors at the prior, r the range residuals, W Huber weights,
        ``gn_huber``, over ``gn_range_sigma``^2, Lambda the prior's information: 1 / its
        variance per axis with the learned gain, else 1 / ``gn_prior_sigma``^2), and the log
        of the update's variance per axis: what a filter would do with the ranges.
    gn_range_sigma, gn_huber, gn_prior_sigma: m; see ``prior_gn_step``.
    length_scale: metres per unit of the network's length inputs and outputs (about the
        scene's radius), so that indoor and tunnel inputs have similar magnitudes.
    residual_scale: metres per unit of the small error-like inputs (residuals at the prior,
        ULS minus prior, the Gauss-Newton step), which would otherwise reach the network as
        ~0.01 next to inputs of ~1.
    graph_layout: how a step's graphs reach the network: ``dense`` (padded tensors, masked
        softmaxes, each item's anchors cut to those it measured: the fast path), ``padded``
        (dense with every anchor slot kept: shapes that never depend on the data, for
        `torch.compile`) or ``sparse`` (`torch_geometric` `HeteroData` through the PyG
        modules: the reference). The same graphs and outputs to float rounding; they differ in
        speed only.
    """

    def __init__(
        self,
        graph_net: Callable[..., nn.Module],
        feat_dim: int = 0,
        with_variance: bool = False,
        use_ls: bool = False,
        ls_rotation: bool = False,
        prior_residual: bool = False,
        prior_gn_step: bool = False,
        gn_range_sigma: float = 0.1,
        gn_huber: float = 0.3,
        gn_prior_sigma: float = 0.3,
        length_scale: float = 1.0,
        residual_scale: float = 0.1,
        graph_layout: str = "dense",
    ):
        super().__init__()
        if not (gn_range_sigma > 0 and gn_huber > 0 and gn_prior_sigma > 0):
            raise ValueError(
                "gn_range_sigma, gn_huber and gn_prior_sigma must be > 0, not "
                f"{gn_range_sigma!r}, {gn_huber!r}, {gn_prior_sigma!r}"
            )
        if graph_layout not in GRAPH_BUILDERS:
            choices = sorted(GRAPH_BUILDERS)
            raise ValueError(f"graph_layout must be one of {choices}, not {graph_layout!r}")
        self.use_ls, self.ls_rotation = bool(use_ls), bool(ls_rotation and use_ls)
        self.prior_residual, self.prior_gn_step = bool(prior_residual), bool(prior_gn_step)
        self.gn_range_sigma, self.gn_huber = float(gn_range_sigma), float(gn_huber)
        self.gn_prior_sigma = float(gn_prior_sigma)
        self.length_scale, self.residual_scale = float(length_scale), float(residual_scale)
        self.graph_layout = graph_layout
        self.with_variance = bool(with_variance)
        body_dim = POSE_DIM + 5 * self.use_ls + 6 * self.ls_rotation + feat_dim
        body_dim += 3 * self.with_variance + 6 * self.prior_gn_step
        self.net = graph_net(
            anchor_dim=ANCHOR_DIM + 4 * self.prior_residual,
            tag_dim=TAG_DIM,
            body_dim=body_dim,
            **({"out_dim": 9} if self.with_variance else {}),
        )

    def forward(
        self,
        x: dict[str, Tensor],
        p_n: Tensor,
        R_n: Tensor,
        frame: tuple[Tensor, Tensor],
        feats: list[Tensor],
        prior_var: Tensor | None = None,
        layout: str | None = None,
    ) -> Measurement:
        """The measurement of one step from the prior pose in N (``p_n`` [B,3], ``R_n``
        [B,3,3]), the step's inputs ``x`` (`RangingOdometry.step`; unmeasured ranges zeroed),
        its frame N (center [B,3], axes [B,3,3]), extra body features and, with the learned
        gain, the prior's variance per axis of N [B,3]."""
        s = self.length_scale
        c, Rn = frame
        anchors_n = points_w_to_n(x["anchors_w"], c[:, None], Rn[:, None])  # [B,A,3]
        body = [p_n / s, rotmat_to_6d(R_n)]
        if self.use_ls:  # ULSG: the ULS x, y in N, and how far the prior is from it
            uls_n = points_w_to_n(x["uls_pos_w"], c, Rn)
            valid = x["uls_valid"].to(p_n.dtype)[:, None]
            body += [
                uls_n[:, :2] / s * valid,
                (uls_n[:, :2] - p_n[:, :2]).clamp(-1.0, 1.0) / self.residual_scale * valid,
                valid,
            ]
            if self.ls_rotation:
                body.append(rotmat_to_6d(rotations_w_to_n(x["uls_R_w"], Rn)) * valid)
        body += feats
        if self.with_variance:
            body.append(_log_variance(prior_var, self.residual_scale))
        extra = None
        if self.prior_residual or self.prior_gn_step:
            _, resid, u = range_residuals(x, p_n, R_n, anchors_n)
        if self.prior_gn_step:
            var = (
                prior_var if prior_var is not None else torch.full_like(p_n, self.gn_prior_sigma**2)
            )
            step, post_var = self._gn_step(x, resid, u, var)
            body += [
                step.clamp(-1.0, 1.0) / self.residual_scale,
                _log_variance(post_var, self.residual_scale),
            ]
        if self.prior_residual:  # per measurement: the residual and direction at the prior
            extra = torch.cat([resid.clamp(-1.0, 1.0)[..., None] / self.residual_scale, u], -1)
        graph = GRAPH_BUILDERS[layout or self.graph_layout](
            anchors_n / s,
            x["ranges"] / s,
            x["mask"],
            x["tags_b"] / s,
            x["tag_valid"],
            torch.cat(body, dim=-1),
            anchor_extra=extra,
        )
        out = self.net(graph)  # [B,6] (with the variance: [B,9])
        variance = None
        if self.with_variance:
            variance = self.residual_scale**2 * torch.exp(out[:, 6:9].clamp(-10.0, 10.0))
        has = x["mask"].flatten(1).any(-1)[:, None]
        return Measurement(out[:, :3] * s, out[:, 3:6], variance, has)

    def _gn_step(
        self, x: dict[str, Tensor], r: Tensor, u: Tensor, var: Tensor
    ) -> tuple[Tensor, Tensor]:
        """``prior_gn_step``: the position step [B,3] and its variance per axis [B,3], in N, of
        one Huber-weighted Gauss-Newton update of the prior (variance ``var`` [B,3]), from its
        residuals ``r`` and unit vectors ``u`` (`range_residuals`)."""
        w = huber_weights(x, r, self.gn_huber) / self.gn_range_sigma**2
        u = u.flatten(1, 2)  # [B,MA,3]
        w = w.flatten(1)[..., None]
        H = (u * w).transpose(1, 2) @ u + torch.diag_embed(1.0 / var.clamp_min(1e-8))
        g = ((u * w) * r.flatten(1)[..., None]).sum(1)  # [B,3]
        H_inv = torch.linalg.inv(H)
        return (H_inv @ g[..., None])[..., 0], torch.diagonal(H_inv, dim1=-2, dim2=-1)


def range_residuals(
    x: dict[str, Tensor], p: Tensor, R: Tensor, anchors: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """At the pose (``p`` [B,3], ``R`` [B,3,3]) with the anchors [B,A,3] in the same frame: the
    tags' lever arms in that frame [B,M,3], the range residuals measured - predicted [B,M,A]
    (0 where not measured) and the anchor-to-tag unit vectors [B,M,A,3] (d range / d tag)."""
    arm = (R[:, None] @ x["tags_b"][..., None])[..., 0]  # [B,M,3]
    diff = (arm + p[:, None])[:, :, None] - anchors[:, None]  # [B,M,A,3]
    pred = diff.norm(dim=-1).clamp_min(1e-6)  # [B,M,A]
    return arm, (x["ranges"] - pred) * x["mask"], diff / pred[..., None]


def huber_weights(x: dict[str, Tensor], r: Tensor, huber: float) -> Tensor:
    """[B,M,A] Huber weights of the residuals ``r`` at scale ``huber`` (m), 0 where a range is
    not measured or its tag not valid."""
    m = (x["mask"] & x["tag_valid"][..., None]).to(r.dtype)
    return m * (huber / r.abs().clamp_min(huber))


def _log_variance(var: Tensor, scale: float) -> Tensor:
    """A variance [B,3] (m^2) as a network input: its log in ``scale`` units, bounded."""
    return torch.log(var / scale**2).clamp(-10.0, 10.0) / 5.0
