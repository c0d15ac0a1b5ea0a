"""Principal-axes frames of point sets (plain torch), the basis of the nominal frame N.

PCA axes have sign and order ambiguities; this module fixes them deterministically:
axes sorted by decreasing spread, the third axis (the normal of the best-fit plane) pointing
up (+z in W; toward +x then +y when horizontal), the first axis toward +x in W (then +y), and
the second completing a right-handed frame.
"""

from __future__ import annotations

import torch
from torch import Tensor


def principal_frame(points: Tensor, weights: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Centroid, rotation and spreads of point sets.

    Args:
        points: [..., A, 3] points in W.
        weights: [..., A] non-negative weights (e.g. a mask of anchors in range).

    Returns:
        center [..., 3], R [..., 3, 3] whose columns are the frame's axes in W (so
        p_w = R @ p_f + center), and spreads [..., 3] (standard deviations along the axes,
        decreasing).
    """
    if weights is None:
        weights = torch.ones(points.shape[:-1], dtype=points.dtype, device=points.device)
    w = weights.to(points.dtype)
    wsum = w.sum(-1, keepdim=True).clamp_min(1e-12)
    center = (w[..., None] * points).sum(-2) / wsum
    d = points - center[..., None, :]
    cov = torch.einsum("...a,...ai,...aj->...ij", w, d, d) / wsum[..., None]
    evals, evecs = torch.linalg.eigh(cov)  # ascending
    evals, evecs = evals.flip(-1), evecs.flip(-1)
    e1, e3 = evecs[..., 0], evecs[..., 2]
    e3 = e3 * _sign_toward(e3, (2, 0, 1))[..., None]
    e1 = e1 * _sign_toward(e1, (0, 1, 2))[..., None]
    e2 = torch.linalg.cross(e3, e1)
    R = torch.stack([e1, e2, e3], dim=-1)
    return center, R, evals.clamp_min(0).sqrt()


def _sign_toward(v: Tensor, order: tuple[int, int, int], eps: float = 1e-6) -> Tensor:
    """+1 or -1 so that the first component of ``v`` (in ``order``) beyond eps is positive."""
    sign = torch.ones_like(v[..., 0])
    decided = torch.zeros_like(sign, dtype=torch.bool)
    for i in order:
        comp = v[..., i]
        here = ~decided & (comp.abs() > eps)
        sign = torch.where(here & (comp < 0), -sign, sign)
        decided = decided | here
    return sign
