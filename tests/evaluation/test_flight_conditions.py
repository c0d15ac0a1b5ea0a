"""Per-flight groups of the hull labels (the paper's "Always In" / "Out to In", Table IV)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from nrio.data.folder import write_sequence
from nrio.data.synthetic import make_sequence
from nrio.data.trajectory import Trajectory
from nrio.evaluation.compare import Run, aggregate, present_flight_groups, table_frame
from nrio.evaluation.conditions import FLIGHT_GROUPS, base_name, flight_group
from nrio.evaluation.runner import evaluate_method
from nrio.geometry.poses import interpolate_poses
from nrio.sim.labels import write_table

# Flights of the data set: steps, first labelled step, steps before OUT_UNTIL are outside the hull.
FLIGHTS = {"in_a": (20, 0), "in_b": (20, 5), "outin": (30, 0)}
OUT_UNTIL = 12  # "outin": steps 0..11 outside the hull, 12..29 inside
HELD = (10, 14)  # "in_b": steps 10..13 carry an earlier pose (valid False)
EXTRA = 3  # "outin": frames the method returns after the ground truth's span


def _labels(name: str, seq) -> pd.DataFrame:
    k = np.arange(len(seq.t))
    first = FLIGHTS[name][1]
    inside = k >= OUT_UNTIL if name == "outin" else np.ones(len(k), bool)
    df = pd.DataFrame(
        {
            "t": seq.t,
            "inside_hull": inside,
            "missing_window": False,
            "few_anchors": False,
            "num_anchors": 4,
            "num_ranges": 8,
            "num_nlos": 0,
            "num_multipath": 0,
        }
    )
    return df.iloc[first:].reset_index(drop=True)  # "in_b": steps before 5 have no label


def _offset(name: str, t: np.ndarray) -> np.ndarray:
    """[T, 3] position error of the fake method, by flight and time (step k at t = 0.1 k)."""
    k = np.rint(np.asarray(t) / 0.1).astype(int)
    d = np.zeros((len(k), 3))
    if name == "in_a":
        d[:] = (0.1, 0.0, 0.2)
    elif name == "in_b":
        d[:] = (0.0, 0.3, 0.0)
        d[k < FLIGHTS["in_b"][1]] = (5.0, 0.0, 0.0)  # unlabelled: not in any flight group
    else:
        d[:] = (0.05, 0.0, 0.0)
        d[k < OUT_UNTIL] = (0.5, 0.0, 0.4)
        d[k >= FLIGHTS["outin"][0]] = (10.0, 0.0, 0.0)  # past the ground truth: not scored
    return d


class _Fake:
    """Ground truth plus `_offset`; "outin" with `EXTRA` frames past its ground truth."""

    name = "fake"

    def estimate(self, seq) -> Trajectory:
        t = seq.t
        if base_name(seq.name) == "outin" and seq.t[-1] == pytest.approx(seq.gt_t[-1]):
            t = np.concatenate([t, t[-1] + 0.1 * np.arange(1, EXTRA + 1)])
        poses = interpolate_poses(seq.gt_t, seq.gt, np.clip(t, seq.gt_t[0], seq.gt_t[-1]))
        poses[:, :3] += _offset(base_name(seq.name), t)
        k = np.rint(t / 0.1).astype(int)
        held = (base_name(seq.name) == "in_b") & (k >= HELD[0]) & (k < HELD[1])
        return Trajectory(t, poses, ~held)


@pytest.fixture
def flights(tmp_path):
    root = tmp_path / "data"
    seqs = {}
    for i, (name, (T, _)) in enumerate(FLIGHTS.items()):
        seq = make_sequence(T=T, name=name, seed=i)
        write_sequence(seq, root / name)
        write_table(_labels(name, seq), root / name, "labels")
        seqs[name] = seq
    return root, seqs


def _rmse(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def _scored(name: str, seq) -> np.ndarray:
    """[n, 3] offsets of the frames a flight group pools: labelled, inside the ground truth."""
    k = np.arange(len(seq.t))
    return _offset(name, seq.t)[k >= FLIGHTS[name][1]]


def test_flights_are_grouped_and_their_labelled_frames_pooled(flights, tmp_path):
    root, seqs = flights
    split = [seqs["in_a"], seqs["in_b"], seqs["outin"]]
    m, _ = evaluate_method(_Fake(), {"test": split}, out_dir=tmp_path, warmup=False, data_root=root)
    inside = np.concatenate([_scored("in_a", seqs["in_a"]), _scored("in_b", seqs["in_b"])])
    outin = _scored("outin", seqs["outin"])
    for group, d, count in (("always_inside", inside, 2), ("outside_to_inside", outin, 1)):
        p = f"fake/test/flights/{group}/"
        assert m[p + "count"] == count
        assert m[p + "num_frames"] == len(d)
        assert m[p + "ape_xy_rmse"] == pytest.approx(_rmse(np.linalg.norm(d[:, :2], axis=1)))
        assert m[p + "ape_xyz_rmse"] == pytest.approx(_rmse(np.linalg.norm(d, axis=1)))
        assert m[p + "ape_z_rmse"] == pytest.approx(_rmse(d[:, 2]))
        assert m[p + "ape_xyz_max"] == pytest.approx(np.linalg.norm(d, axis=1).max())
    assert m["fake/test/flights/always_inside/num_frames"] == 20 + 15
    assert m["fake/test/flights/outside_to_inside/num_frames"] == 30
    # by hand: 20 frames 0.1 m and 15 frames 0.3 m off; 12 frames 0.5 m and 18 frames 0.05 m off
    xy_in = np.sqrt((20 * 0.1**2 + 15 * 0.3**2) / 35)
    xy_outin = np.sqrt((12 * 0.5**2 + 18 * 0.05**2) / 30)
    assert m["fake/test/flights/always_inside/ape_xy_rmse"] == pytest.approx(xy_in)
    assert m["fake/test/flights/outside_to_inside/ape_xy_rmse"] == pytest.approx(xy_outin)
    xyz_outin = np.sqrt((12 * (0.5**2 + 0.4**2) + 18 * 0.05**2) / 30)
    assert m["fake/test/flights/outside_to_inside/ape_xyz_rmse"] == pytest.approx(xyz_outin)
    # empty groups give no keys at all (no NaN figures)
    for group in ("inside_to_outside", "always_outside"):
        assert not [k for k in m if f"/flights/{group}/" in k]
    assert not [k for k, v in m.items() if isinstance(v, float) and not np.isfinite(v)]
    # the flight groups pool the same frames as the per-frame hull conditions
    by_frame = (
        m["fake/test/cond/inside_hull/num_frames"] + m["fake/test/cond/outside_hull/num_frames"]
    )
    assert sum(m[f"fake/test/flights/{g}/num_frames"] for g in FLIGHT_GROUPS[:2]) == by_frame


def test_unscored_frames_stay_out_and_held_frames_count_as_in_the_cond_keys(flights, tmp_path):
    root, seqs = flights
    split = {"test": [seqs["in_b"], seqs["outin"]]}
    m, _ = evaluate_method(_Fake(), split, warmup=False, data_root=root)
    # "outin": the frames past the ground truth's span (10 m off, and within the labels' hold
    # time of the last label) are counted, not scored
    assert m["fake/test/outin/frames_outside_gt"] == EXTRA
    assert m["fake/test/flights/outside_to_inside/ape_xy_max"] == pytest.approx(0.5)
    assert m["fake/test/flights/outside_to_inside/num_frames"] == 30
    # "in_b": its 5 unlabelled frames (5 m off) are in the split's figures, in no flight group
    assert m["fake/test/in_b/num_frames"] == 20
    assert m["fake/test/flights/always_inside/num_frames"] == 15
    assert m["fake/test/flights/always_inside/ape_xy_rmse"] == pytest.approx(0.3)
    assert m["fake/test/flights/always_inside/ape_xyz_max"] == pytest.approx(0.3)
    # frames carrying an earlier pose are scored as held poses and counted in valid_fraction,
    # as in the cond keys
    held = HELD[1] - HELD[0]
    assert m["fake/test/flights/always_inside/valid_fraction"] == pytest.approx(1 - held / 15)
    assert m["fake/test/flights/outside_to_inside/valid_fraction"] == 1.0


def test_a_split_without_a_group_has_no_keys_for_it_and_a_slice_has_its_own_group(flights):
    root, seqs = flights
    tail = seqs["outin"].fraction_slice(0.5, 1.0, name="outin[0.5:]")  # steps 15..29: inside
    m, _ = evaluate_method(
        _Fake(), {"val": [seqs["in_a"]], "test": [tail]}, warmup=False, data_root=root
    )
    assert m["fake/val/flights/always_inside/count"] == 1
    assert m["fake/test/flights/always_inside/count"] == 1
    assert m["fake/test/flights/always_inside/ape_xy_rmse"] == pytest.approx(0.05)
    assert not [k for k in m if "/flights/" in k and "/always_inside/" not in k]


def test_no_labels_no_flight_keys():
    seq = make_sequence(T=20, name="plain")
    m, _ = evaluate_method(_Fake(), {"test": [seq]}, warmup=False)
    assert "fake/test/ape_xy_rmse" in m and not [k for k in m if "/flights/" in k]


def _group(inside, found=None) -> str | None:
    inside = np.asarray(inside, bool)
    found = np.ones(len(inside), bool) if found is None else np.asarray(found, bool)
    return flight_group(pd.DataFrame({"inside_hull": inside}), found)


def test_flight_group_by_the_labelled_frames_in_time_order():
    assert _group([1, 1, 1]) == "always_inside"
    assert _group([0, 0, 1, 1]) == "outside_to_inside"
    assert _group([0, 1, 0]) == "outside_to_inside"  # starts outside, flies in, leaves again
    assert _group([1, 0, 0]) == "inside_to_outside"
    assert _group([1, 0, 1]) == "inside_to_outside"
    assert _group([0, 0]) == "always_outside"
    # only labelled frames decide: an unlabelled outside frame does not make it "Out to In"
    assert _group([0, 1, 1], found=[0, 1, 1]) == "always_inside"
    assert _group([0, 1], found=[0, 0]) is None
    assert _group([]) is None


def test_compare_tables_show_the_flight_groups(flights, tmp_path):
    root, seqs = flights
    split = [seqs["in_a"], seqs["outin"]]
    m, _ = evaluate_method(_Fake(), {"test": split}, warmup=False, data_root=root)
    run = Run(tmp_path, "outdoor", None, None, (), m)
    assert present_flight_groups([run], "test") == ["always_inside", "outside_to_inside"]
    rows, conds = aggregate([run], "test", ["ape_xy_rmse", "ape_xyz_rmse"])
    flights_present = present_flight_groups([run], "test")
    _, t4, wide = table_frame(
        rows, "test", ["ape_xy_rmse", "ape_xyz_rmse"], conds, 3, flights_present
    )
    cols = list(t4.columns)  # "<scene> <group or condition> <metric>"
    first, out_in, by_frame = (
        "outdoor always_inside xy",
        "outdoor outside_to_inside xyz",
        "outdoor inside_hull xy",
    )
    assert cols.index(first) < cols.index(out_in) < cols.index(by_frame)
    assert not [c for c in cols if "always_outside" in c or "inside_to_outside" in c]
    fake = t4[t4["method"] == "fake"].iloc[0]
    assert fake[first] == f"{0.1:.3f} ± 0.000"
    w = wide[wide["method"] == "fake"].iloc[0]
    assert w["test/flights/outside_to_inside/count/mean"] == 1
    xy = m["fake/test/flights/outside_to_inside/ape_xy_rmse"]
    assert w["test/flights/outside_to_inside/ape_xy_rmse/mean"] == pytest.approx(xy)
