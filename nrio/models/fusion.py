"""The recurrent ranging(-inertial) odometry model: one step = prior -> graph -> pose.

Variants are compositions of the same parts (chosen by config, never by subclassing):
- UG: the graph network alone; its prior is its own previous estimate.
- ULSG: UG whose body node also carries the least-squares (ULS) x, y in N.
- IR-UG / IR-ULSG (with an IMU network): the prior is the previous estimate (+) the IMU delta and
  the inertial features join the body node (see the inertial-network issue).

Per step k the model works in that step's nominal frame N_k: the prior is transformed W -> N_k,
the network predicts the pose in N_k, and the estimate is transformed back to W to become the
next step's prior. Steps without any range return the prior unchanged.
"""

from __future__ import annotations

from collections.abc import Callable

import roma
import torch
from torch import Tensor, nn

from nrio.geometry.nominal import points_n_to_w, points_w_to_n, rotations_w_to_n
from nrio.geometry.rotations import rotmat_to_6d, yaw_of, yaw_rotmat
from nrio.graphs.builder import build_graphs

STEP_INPUTS = ("n_center", "n_rot", "ranges", "mask", "uls_pos_w", "uls_valid", "uls_R_w")
ANCHOR_DIM, TAG_DIM, POSE_DIM = 4, 3, 9  # anchor (xyz in N, range), tag (xyz in B), pose (xyz, 6-D)


class RangingOdometry(nn.Module):
    """Args:
    graph_net: a callable (anchor_dim, tag_dim, body_dim) -> nn.Module (a Hydra partial of
        `nrio.models.uwb_gat.UWBGraphNet`).
    name: the variant's name (ug, ulsg, ...), used for metric keys.
    use_ls: add the ULS x, y in N, its offset from the prior and its validity to the body node
        (ULSG).
    ls_rotation: with ``use_ls``, also add the ULS orientation in N (6-D); the paper gives the
        network the ULS x, y only, which leaves the heading to drift on long online runs.
    prior_residual: add to each anchor node the measured range minus the one predicted from
        the prior, and the unit vector from the anchor to the prior's tag position (inputs the
        paper's network has to derive itself; off in the paper-faithful configs).
    length_scale: metres per unit of the networks' length inputs and outputs (≈ the scene's
        radius), so that indoor and tunnel inputs have similar magnitudes.
    residual_scale: metres per unit of the small error-like inputs (range residuals at the
        prior, ULS minus prior): centimetre signals would otherwise reach the network as ~0.01
        next to inputs of ~1, and training can stall for epochs before it uses them.
    """

    def __init__(
        self,
        graph_net: Callable[..., nn.Module],
        name: str = "ug",
        use_ls: bool = False,
        ls_rotation: bool = False,
        prior_residual: bool = False,
        length_scale: float = 1.0,
        residual_scale: float = 0.1,
    ):
        super().__init__()
        self.name = name
        self.use_ls = use_ls
        self.ls_rotation = ls_rotation and use_ls
        self.prior_residual = prior_residual
        self.length_scale = float(length_scale)
        self.residual_scale = float(residual_scale)
        body_dim = POSE_DIM + (5 if use_ls else 0) + (6 if self.ls_rotation else 0)
        self.graph_net = graph_net(
            anchor_dim=ANCHOR_DIM + 4 * int(prior_residual), tag_dim=TAG_DIM, body_dim=body_dim
        )

    # ------------------------------------------------------------------------------ step
    def step(
        self, p_w: Tensor, R_w: Tensor, x: dict[str, Tensor]
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One time step for a batch of B items.

        Args:
            p_w, R_w: [B, 3], [B, 3, 3] the prior pose in W.
            x: step inputs: ``anchors_w`` [B,A,3], ``tags_b`` [B,M,3], ``tag_valid`` [B,M],
                ``n_center`` [B,3], ``n_rot`` [B,3,3], ``ranges``/``mask`` [B,M,A],
                ``uls_pos_w`` [B,3], ``uls_R_w`` [B,3,3], ``uls_valid`` [B], ``planar`` [B],
                ``height`` [B].

        Returns:
            the estimate in W (p_w [B,3], R_w [B,3,3]) and in N (p_n, R_n).
        """
        s = self.length_scale
        # Unmeasured entries may hold anything (NaN included): they must never reach a network.
        x = dict(x, ranges=torch.where(x["mask"], x["ranges"], torch.zeros_like(x["ranges"])))
        c, Rn = x["n_center"], x["n_rot"]
        p_n = points_w_to_n(p_w, c, Rn)  # [B,3]
        R_n = rotations_w_to_n(R_w, Rn)  # [B,3,3]
        anchors_n = points_w_to_n(x["anchors_w"], c[:, None], Rn[:, None])  # [B,A,3]
        body = [p_n / s, rotmat_to_6d(R_n)]
        if self.use_ls:
            uls_n = points_w_to_n(x["uls_pos_w"], c, Rn)
            valid = x["uls_valid"].to(p_n.dtype)[:, None]
            # ULSG: the ULS x, y in N, and how far the prior is from it (in residual units)
            body += [
                uls_n[:, :2] / s * valid,
                (uls_n[:, :2] - p_n[:, :2]).clamp(-1.0, 1.0) / self.residual_scale * valid,
                valid,
            ]
            if self.ls_rotation:
                body.append(rotmat_to_6d(rotations_w_to_n(x["uls_R_w"], Rn)) * valid)
        extra = None
        if self.prior_residual:
            # What one Gauss-Newton step would use: the range residual at the prior and the
            # unit vector from the anchor to the prior's tag position, per measurement.
            tags_n = (R_n[:, None] @ x["tags_b"][..., None])[..., 0] + p_n[:, None]  # [B,M,3]
            diff = tags_n[:, :, None] - anchors_n[:, None]  # [B,M,A,3]
            pred = diff.norm(dim=-1).clamp_min(1e-6)  # [B,M,A]
            resid = ((x["ranges"] - pred) * x["mask"]).clamp(-1.0, 1.0)[..., None]
            resid = resid / self.residual_scale
            extra = torch.cat([resid, diff / pred[..., None]], dim=-1)
        graph = build_graphs(
            anchors_n / s,
            x["ranges"] / s,
            x["mask"],
            x["tags_b"] / s,
            x["tag_valid"],
            torch.cat(body, dim=-1),
            anchor_extra=extra,
        )
        out = self.graph_net(graph)  # [B,6]
        has = x["mask"].flatten(1).any(-1)[:, None]  # steps without ranges keep their prior
        p_new_n = p_n + torch.where(has, out[:, :3] * s, torch.zeros_like(p_n))
        dR = roma.rotvec_to_rotmat(torch.where(has, out[:, 3:], torch.zeros_like(p_n)))
        R_new_n = R_n @ dR
        p_new_w = points_n_to_w(p_new_n, c, Rn)
        R_new_w = Rn @ R_new_n
        # Planar sequences: the body stays level at its known height.
        planar = x["planar"][:, None]
        p_new_w = torch.where(
            planar, torch.cat([p_new_w[:, :2], x["height"][:, None]], dim=-1), p_new_w
        )
        R_new_w = torch.where(planar[..., None], yaw_rotmat(yaw_of(R_new_w)), R_new_w)
        return p_new_w, R_new_w, points_w_to_n(p_new_w, c, Rn), rotations_w_to_n(R_new_w, Rn)

    # ---------------------------------------------------------------------------- rollout
    def rollout(
        self, batch: dict[str, Tensor], p0_w: Tensor, R0_w: Tensor, tbptt: int | None = None
    ) -> dict[str, Tensor]:
        """Run K steps of a batch of windows, each step's estimate being the next prior.

        Args:
            batch: per-step tensors [B, K, ...] (see `step`) and per-window ones [B, ...]
                (``anchors_w``, ``tags_b``, ``tag_valid``, ``planar``, ``height``).
            p0_w, R0_w: the prior of the first step.
            tbptt: detach the recurrent state every ``tbptt`` steps (None: full BPTT).

        Returns:
            ``p_w`` [B,K,3], ``R_w`` [B,K,3,3], ``p_n`` [B,K,3], ``R_n`` [B,K,3,3].
        """
        K = batch["ranges"].shape[1]
        static = {k: batch[k] for k in ("anchors_w", "tags_b", "tag_valid", "planar", "height")}
        p, R = p0_w, R0_w
        outs: dict[str, list[Tensor]] = {"p_w": [], "R_w": [], "p_n": [], "R_n": []}
        for k in range(K):
            if tbptt and k and k % tbptt == 0:
                p, R = p.detach(), R.detach()
            x = dict(static)
            for key in STEP_INPUTS:
                x[key] = batch[key][:, k]
            p, R, p_n, R_n = self.step(p, R, x)
            for key, v in zip(("p_w", "R_w", "p_n", "R_n"), (p, R, p_n, R_n), strict=True):
                outs[key].append(v)
        return {k: torch.stack(v, dim=1) for k, v in outs.items()}
