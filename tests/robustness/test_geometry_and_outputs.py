"""Degenerate geometry (ULS flags the frame instead of a confident wrong pose) and outputs
(atomic, never NaN/inf)."""

from __future__ import annotations

import errno
import json

import numpy as np
import pytest

from nrio.baselines.uls import ULS
from nrio.data.synthetic import ANCHORS_BOX, make_sequence
from nrio.evaluation import tum
from nrio.evaluation.runner import evaluate_method, write_json
from nrio.evaluation.tum import read_tum, write_tum
from nrio.geometry.nominal import anchor_plane
from nrio.lsq.uls import STATUS_AMBIGUOUS, STATUS_OK, solve_sequence

COLINEAR = np.array([[x, 0.0, 1.0] for x in (-3.0, -1.0, 1.0, 3.0)])
COPLANAR = np.array([[-3, -3, 1.0], [3, -3, 1.0], [3, 3, 1.0], [-3, 3, 1.0]])
TAGS_3D = np.array([[0.3, 0.0, 0.0], [-0.2, 0.3, 0.1], [-0.2, -0.3, 0.0], [0.0, 0.0, 0.4]])

FLAGGED = {  # name: (anchors, planar): every frame must be flagged, none OK
    "one anchor, 6-DoF": (ANCHORS_BOX[:1], False),
    "one anchor, planar": (ANCHORS_BOX[:1], True),
    "two anchors, 6-DoF": (ANCHORS_BOX[:2], False),
    "colinear anchors, 6-DoF": (COLINEAR, False),
    "tag 1 km outside the hull, 6-DoF": (ANCHORS_BOX - [1000, 0, 0], False),
}
SOLVED = {  # name: (anchors, planar, height, solve options): OK and accurate
    "two anchors, planar": (ANCHORS_BOX[:2], True, 1.0, {}),
    "colinear anchors, planar": (COLINEAR, True, 1.0, {}),
    "coplanar anchors, planar": (COPLANAR, True, 1.0, {}),
    "coplanar anchors, 6-DoF, tags below (side=-1)": (COPLANAR, False, -1.0, {"side": -1}),
    "coplanar anchors, 6-DoF, tags above (side=+1)": (COPLANAR, False, 3.0, {"side": 1.0}),
}


def _err(res, seq):
    return np.linalg.norm(res.poses[:, :3].numpy() - seq.gt[:, :3], axis=1)


@pytest.mark.parametrize("name", list(FLAGGED))
def test_degenerate_geometry_is_flagged_never_ok(name):
    anchors, planar = FLAGGED[name]
    seq = make_sequence(T=8, planar=planar, anchors=anchors, noise=0.02)
    res = solve_sequence(seq, residual="range")
    assert not (res.status == STATUS_OK).any()
    assert np.isfinite(res.poses.numpy()).all()


@pytest.mark.parametrize("name", list(SOLVED))
def test_solvable_low_anchor_geometry_is_solved(name):
    anchors, planar, height, kw = SOLVED[name]
    seq = make_sequence(T=8, planar=planar, anchors=anchors, height=height, noise=0.0)
    res = solve_sequence(seq, residual="range", **kw)
    assert (res.status == STATUS_OK).all() and _err(res, seq).max() < 1e-3


@pytest.mark.parametrize("offset", [20.0, 100.0, 1000.0])
@pytest.mark.parametrize("planar", [False, True])
def test_tag_far_outside_the_hull_reports_its_dop(offset, planar):
    """Far from the anchors a frame is either flagged or its error stays within what its DOP
    says (5 sigma of the range noise times the dilution of precision)."""
    noise = 0.05
    seq = make_sequence(T=8, planar=planar, anchors=ANCHORS_BOX - [offset, 0, 0], noise=noise)
    res = solve_sequence(seq, residual="range")
    ok = (res.status == STATUS_OK).numpy()
    assert np.isfinite(res.poses.numpy()).all()
    bound = 5 * res.dop.numpy() * noise + 1e-3
    assert (_err(res, seq)[ok] <= bound[ok]).all()


MIRRORED = {  # coplanar anchors, 6-DoF, no side prior: (anchors, body height, tags)
    "three anchors (always coplanar)": (ANCHORS_BOX[:3], 1.0, None),
    "coplanar anchors, tags above": (COPLANAR, 3.0, None),
    "coplanar anchors, tags below": (COPLANAR, -1.0, None),
    "coplanar anchors, four non-coplanar tags": (COPLANAR, 3.0, TAGS_3D),
}


@pytest.mark.parametrize("name", list(MIRRORED))
@pytest.mark.parametrize("noise", [0.0, 0.02])
def test_coplanar_mirror_images_are_flagged_ambiguous(name, noise):
    """Ranges to coplanar anchors fit a pose and its mirror image through their plane: without
    a side prior ULS flags the frame instead of picking one (when the tags themselves are not
    coplanar the mirror image is no rigid motion, and the frame is solved). A frame left OK is
    within what its dilution of precision says."""
    anchors, height, tags = MIRRORED[name]
    seq = make_sequence(T=8, anchors=anchors, height=height, noise=noise, tags=tags)
    res = solve_sequence(seq, residual="range")
    ok = (res.status == STATUS_OK).numpy()
    assert (_err(res, seq)[ok] < 0.05 + 5 * noise * res.dop.numpy()[ok]).all()
    if tags is None:
        assert (res.status[~res.valid] == STATUS_AMBIGUOUS).all() and ok.mean() <= 0.25
    else:
        assert ok.all()
    for side in (-1, 1):  # a side prior picks the mirror image on that side
        res = solve_sequence(seq, residual="range", side=side)
        wanted = (height - COPLANAR[0, 2]) * side > 0 if anchors is COPLANAR else None
        if wanted or tags is not None:
            assert res.valid.all() and _err(res, seq).max() < 0.05 + 5 * noise


def test_tags_in_the_coplanar_anchors_plane_are_solved_or_flagged():
    """In the anchors' plane both mirror images coincide: frames are solved or flagged."""
    seq = make_sequence(T=8, anchors=COPLANAR, height=1.0, noise=0.0)
    res = solve_sequence(seq, residual="range")
    ok = (res.status == STATUS_OK).numpy()
    assert (_err(res, seq)[ok] < 0.05).all()


def test_mirror_test_prefers_the_better_fit_of_slightly_non_coplanar_anchors():
    """Anchors 0.5 m apart in height are coplanar by ULS's test (spread along the normal
    0.25 m < 0.1 x 3 m) but their ranges tell the mirror images apart: a wrong side prior
    loses to the ranges."""
    anchors = COPLANAR + np.array([[0, 0, 0.0], [0, 0, 0.5], [0, 0, 0.0], [0, 0, 0.5]])
    assert anchor_plane(anchors)[3]
    seq = make_sequence(T=8, anchors=anchors, height=3.0, noise=0.001)
    res = solve_sequence(seq, residual="range", side=-1)  # the prior is wrong; ranges win
    assert res.valid.all() and _err(res, seq).max() < 0.05


# ---------------------------------------------------------------------------- outputs
@pytest.mark.parametrize("name", list(FLAGGED))
def test_degenerate_sequences_write_finite_outputs(name, tmp_path):
    anchors, planar = FLAGGED[name]
    seq = make_sequence(T=8, planar=planar, anchors=anchors, noise=0.02, name="deg")
    metrics, _ = evaluate_method(ULS(), {"test": [seq]}, out_dir=tmp_path, warmup=False)
    assert metrics["uls/test/valid_fraction"] == 0.0
    files = list(tmp_path.rglob("*.tum"))
    assert files
    for p in files:
        t, poses = read_tum(p)
        assert np.isfinite(poses).all()
    write_json(tmp_path / "metrics.json", metrics)
    json.loads((tmp_path / "metrics.json").read_text())


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_write_tum_refuses_non_finite_and_leaves_the_file(tmp_path, bad):
    seq = make_sequence(T=5)
    p = write_tum(tmp_path / "x.tum", seq.t, seq.gt)
    before = p.read_bytes()
    poses = seq.gt.copy()
    poses[3, 1] = bad
    with pytest.raises(ValueError, match="non-finite.*index 3"):
        write_tum(p, seq.t, poses)
    assert p.read_bytes() == before


def test_write_json_refuses_non_finite(tmp_path):
    with pytest.raises(ValueError):
        write_json(tmp_path / "m.json", {"a": float("nan")})
    assert not (tmp_path / "m.json").exists()


def test_write_tum_enospc_keeps_the_previous_file(tmp_path, full_disk):
    seq = make_sequence(T=5)
    folder = tmp_path / "trajectories"
    folder.mkdir()
    p = write_tum(folder / "x.tum", seq.t, seq.gt)
    before = p.read_bytes()
    full_disk(tum)
    with pytest.raises(OSError) as e:
        write_tum(p, seq.t, seq.gt + 1)
    assert e.value.errno == errno.ENOSPC and p.read_bytes() == before
    assert [x.name for x in folder.iterdir()] == ["x.tum"]


def test_read_tum_refuses_non_finite(tmp_path):
    p = tmp_path / "x.tum"
    p.write_text("0 0 0 0 0 0 0 1\n1 nan 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="row 2"):
        read_tum(p)
