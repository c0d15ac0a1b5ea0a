"""Nominal frame: determinism, continuity, degenerate anchor sets and W<->N round trips."""

from __future__ import annotations

import numpy as np
import pytest
import roma
import torch

from nrio.geometry.nominal import (
    nominal_frames,
    points_n_to_w,
    points_w_to_n,
    rotations_n_to_w,
    rotations_w_to_n,
    vectors_n_to_w,
    vectors_w_to_n,
)


def _is_rotation(R):
    return np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-9) and np.allclose(
        np.linalg.det(R), 1.0
    )


def test_horizontal_anchor_box_gives_up_axis_and_centroid():
    anchors = np.array([[-4, -3, 1.0], [4, -3, 1.1], [4, 3, 1.0], [-4, 3, 1.05]])
    c, R = nominal_frames(anchors, np.ones((3, 4), bool))
    np.testing.assert_allclose(c[0], anchors.mean(0))
    assert _is_rotation(R)
    assert R[0, 2, 2] > 0.99  # e3 up
    assert R[0, 0, 0] > 0.99  # e1 along the long side, toward +x


def test_deterministic_under_anchor_order():
    rng = np.random.default_rng(0)
    anchors = rng.normal(size=(7, 3)) * [5, 2, 0.3]
    perm = rng.permutation(7)
    c1, R1 = nominal_frames(anchors, np.ones((1, 7), bool))
    c2, R2 = nominal_frames(anchors[perm], np.ones((1, 7), bool))
    np.testing.assert_allclose(c1, c2)
    np.testing.assert_allclose(R1, R2, atol=1e-9)


def test_colinear_and_single_anchor_sets():
    anchors = np.array([[0, 0, 2.0], [10, 0, 2.0], [20, 0, 2.0], [5, 5, 2.0]])
    in_range = np.array([[1, 1, 1, 1], [1, 1, 1, 0], [0, 1, 0, 0], [0, 0, 0, 0]], bool)
    c, R = nominal_frames(anchors, in_range)
    assert _is_rotation(R)
    np.testing.assert_allclose(R[1, :, 0], [1, 0, 0], atol=1e-9)  # along the line
    np.testing.assert_allclose(R[1, :, 2], [0, 0, 1], atol=1e-9)  # completed with up
    np.testing.assert_allclose(c[2], anchors[1])  # single anchor: its position ...
    np.testing.assert_allclose(R[2], R[1])  # ... and the previous axes
    np.testing.assert_allclose(c[3], c[2])  # nothing in range: carry everything
    np.testing.assert_allclose(R[3], R[2])


def test_continuous_along_a_curved_corridor():
    """Anchors along a circular corridor, switched in and out: N turns smoothly, never flips."""
    s = np.linspace(0, np.pi, 60)
    anchors = np.concatenate(
        [np.stack([r * np.cos(s), r * np.sin(s), np.full_like(s, 2.0)], 1) for r in (95.0, 105.0)]
    )
    T = 300
    center_arc = np.linspace(0.05, np.pi - 0.05, T)
    ang = np.arctan2(anchors[:, 1], anchors[:, 0])
    in_range = np.abs(ang[None] - center_arc[:, None]) < 0.15
    _, R = nominal_frames(anchors, in_range)
    assert _is_rotation(R)
    # angle between consecutive frames stays small, e1 follows the tangent
    rel = np.einsum("tji,tjk->tik", R[:-1], R[1:])
    angles = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert angles.max() < 10.0
    assert (R[:, 2, 2] > 0.99).all()


@pytest.mark.parametrize("dtype", [torch.float64])
def test_round_trips(dtype):
    g = torch.Generator().manual_seed(0)
    c = torch.randn(5, 3, generator=g, dtype=dtype)
    R = roma.random_rotmat(5, dtype=dtype)
    p = torch.randn(5, 3, generator=g, dtype=dtype)
    Rb = roma.random_rotmat(5, dtype=dtype)
    torch.testing.assert_close(points_n_to_w(points_w_to_n(p, c, R), c, R), p)
    torch.testing.assert_close(vectors_n_to_w(vectors_w_to_n(p, R), R), p)
    torch.testing.assert_close(rotations_n_to_w(rotations_w_to_n(Rb, R), R), Rb)
    # distances are invariant, so ranges need no transformation
    q = torch.randn(5, 3, generator=g, dtype=dtype)
    d_w = (p - q).norm(dim=-1)
    d_n = (points_w_to_n(p, c, R) - points_w_to_n(q, c, R)).norm(dim=-1)
    torch.testing.assert_close(d_w, d_n)
