"""height_scan: a frame's ranges fix the height where the anchors span heights, and leave the
mirror through their plane where they do not."""

import numpy as np
import pytest

from nrio.data.synthetic import make_sequence
from nrio.sim.height_scan import OFFSETS, height_scan

PLANE = np.array(
    [[-4, -3, 2.0], [4, -3, 2.0], [4, 3, 2.0], [-4, 3, 2.0], [0, -3.5, 2.0], [0, 3.5, 2.0]]
)
TAGS_FLAT = np.array([[0.2, 0.0, 0.0], [-0.1, 0.2, 0.0], [-0.1, -0.2, 0.0]])


def _scan(seq, **kw):
    return height_scan(seq.ranges, seq.mask, seq.anchors_w, seq.tags_b, seq.gt_at_steps(), **kw)


def test_exact_ranges_to_anchors_at_several_heights_find_the_truth():
    seq = make_sequence(T=20)  # anchors from 0.2 to 2.5 m
    best = _scan(seq)
    assert np.all(np.abs(best) < 1e-9)


def test_coplanar_anchors_leave_the_mirror_height():
    # level tags at 2.6 m, 0.6 m above the anchors' plane: the mirror is 1.2 m below the truth
    seq = make_sequence(T=20, planar=True, height=2.6, anchors=PLANE, tags=TAGS_FLAT)
    cost_ties = _scan(seq)
    assert np.all(np.isin(np.round(cost_ties, 6), [0.0, -1.2]))
    # a bias of a few centimetres on every range moves the minimum off both
    biased = make_sequence(T=20, planar=True, height=2.6, anchors=PLANE, tags=TAGS_FLAT)
    biased.ranges = biased.ranges + 0.05
    best = _scan(biased)
    assert np.all(np.abs(best) > 0.1) and np.all(np.abs(best + 1.2) > 0.1)


def test_frames_with_too_few_ranges_are_nan():
    seq = make_sequence(T=10)
    seq.mask[:5] = False
    seq.mask[:5, 0, :3] = True  # 3 ranges
    best = _scan(seq, min_ranges=4)
    assert np.isnan(best[:5]).all() and np.isfinite(best[5:]).all()
    assert set(np.round(best[5:], 6)) <= set(OFFSETS)


@pytest.mark.filterwarnings("ignore:sequence 'test_000'.*no fitted bias")  # one short train flight
def test_height_report_on_a_tiny_tunnel(tiny, tmp_path):
    from nrio.sim.height_scan import height_report

    rows = height_report(tiny("tunnel", duration=14.0), root=tmp_path)
    cases = {r["case"] for r in rows}
    assert len(cases) == 4 and "... no NLOS or multipath" in cases
    for r in rows:
        assert r["frames"] > 0 and 0 <= r["near_truth"] <= 1 and 0 <= r["near_mirror"] <= 1
        assert np.isfinite(r["rms"])
    # every case scans the same frames, band by band (fewer where ranges were dropped)
    by = {}
    for r in rows:
        by.setdefault(r["|z - plane|"], []).append(r["frames"])
    assert all(f[0] == f[1] == f[2] >= f[3] for f in by.values())
