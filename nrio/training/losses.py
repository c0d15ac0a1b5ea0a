"""The paper's combined loss: lambda_rel * L_rel^W + L_abs^N (both mean squared errors)."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class CombinedLoss(nn.Module):
    """L = lambda_rel * L_rel^W + L_abs^N (+ rot_weight * a rotation term).

    - L_abs^N: mean over steps of ||p^N - p_hat^N||^2, positions in each step's nominal frame.
    - L_rel^W: mean of ||dp^W - dp_hat^W||^2 over consecutive steps; dp_hat is the IMU
      network's delta when the model has one, else the difference of consecutive estimates.
    - rotation: mean squared chordal distance ||R - R_hat||_F^2 / 2 in N (0 for identical).

    Args:
        lambda_rel: weight of the relative term (the paper: 1.0).
        rot_weight: weight of the rotation term (m^2 per unit chordal error; 0 disables it).
    """

    def __init__(self, lambda_rel: float = 1.0, rot_weight: float = 0.0):
        super().__init__()
        self.lambda_rel = float(lambda_rel)
        self.rot_weight = float(rot_weight)

    def forward(
        self,
        out: dict[str, Tensor],
        gt_p_w: Tensor,
        gt_R_w: Tensor,
        n_center: Tensor,
        n_rot: Tensor,
        valid: Tensor | None = None,
        rot_valid: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Args: model outputs [B,K,...], ground truth in W [B,K,3] / [B,K,3,3], the steps'
        nominal frames, an optional [B,K] mask of steps that count, and an optional [B] mask
        of windows whose rotation counts (False: nothing observes it, e.g. one tag, no IMU)."""
        gt_p_n = ((gt_p_w - n_center).unsqueeze(-2) @ n_rot).squeeze(-2)
        gt_R_n = n_rot.transpose(-1, -2) @ gt_R_w
        w = torch.ones(gt_p_w.shape[:2], dtype=gt_p_w.dtype, device=gt_p_w.device)
        if valid is not None:
            w = w * valid.to(w.dtype)
        abs_err = ((out["p_n"] - gt_p_n) ** 2).sum(-1)
        l_abs = (abs_err * w).sum() / w.sum().clamp_min(1)
        d_gt, wr = gt_p_w[:, 1:] - gt_p_w[:, :-1], w[:, 1:] * w[:, :-1]
        p_hat = out["p_w"]  # the IMU network's deltas where it has one, else the estimates'
        d_hat = out["delta_w"][:, 1:] if "delta_w" in out else p_hat[:, 1:] - p_hat[:, :-1]
        l_rel = (((d_hat - d_gt) ** 2).sum(-1) * wr).sum() / wr.sum().clamp_min(1)
        w_rot = w if rot_valid is None else w * rot_valid.to(w.dtype)[:, None]
        l_rot = (((out["R_n"] - gt_R_n) ** 2).sum((-1, -2)) / 2 * w_rot).sum()
        l_rot = l_rot / w_rot.sum().clamp_min(1)
        total = l_abs + self.lambda_rel * l_rel + self.rot_weight * l_rot
        return {"loss": total, "abs": l_abs, "rel": l_rel, "rot": l_rot}
