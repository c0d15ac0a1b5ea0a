"""The rover scene and the options it uses: round-robin ranging, one tag, per-flight anchor
layouts (unseen val/test layouts, test_seen over the train layouts), a ground vehicle."""

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from nrio.cli.sim import run
from nrio.config import config_dir
from nrio.data.folder import read_sequence, read_split
from nrio.evaluation.conditions import align_labels
from nrio.geometry.poses import tag_positions_w
from nrio.sim.generate import Simulator, load_scene_config, parse_name, split_names
from nrio.sim.imu import integrate_imu
from nrio.sim.labels import labels_at, read_labels, read_range_labels, read_splits
from nrio.sim.layouts import distance_to_polygons, hull_area
from nrio.sim.uwb import UwbParams, poll_schedule

SPLITS = ("train", "val", "test", "test_seen")


def rover(duration=8.0, counts=(3, 2, 2, 2), **over) -> dict:
    """The rover scene with few, short flights; ``over`` is merged over it."""
    splits = {s: {"count": c, "duration": duration} for s, c in zip(SPLITS, counts, strict=True)}
    return load_scene_config("rover", {"splits": splits, **over})


def lossless(cfg: dict) -> dict:
    """No loss but the scheduled drops: every exchange of a surviving poll returns a range."""
    cfg["uwb"]["packet_loss"] = 0.0
    for kind in cfg["uwb"]["nlos"].values():
        kind["loss"] = 0.0
    return cfg


def test_round_robin_steps_hold_one_range_each_at_the_per_anchor_rate():
    cfg = lossless(rover(duration=20.0))
    cfg["uwb"]["poll_drop"] = 0.0
    sim = Simulator(cfg)
    seq = sim.sequence("train", 0).sequence
    A, rate, jitter = seq.num_anchors, cfg["uwb"]["poll_rate"], cfg["uwb"]["poll_jitter"]
    assert seq.num_tags == 1 and 4 <= A <= 8
    assert (seq.mask.sum(axis=(1, 2)) == 1).all()  # one range per step
    # Nothing dropped: every exchange stamped within the 20 s is a step.
    assert seq.num_steps in (int(20.0 * rate), int(20.0 * rate) + 1)
    slot = np.round(seq.t * rate).astype(int)
    np.testing.assert_array_equal(slot, np.arange(seq.num_steps))  # one exchange per slot
    delay = seq.t - slot / rate
    assert delay.min() >= -1e-9 and delay.max() < jitter and delay.std() > jitter / 5
    anchor = seq.mask[:, 0].argmax(axis=1)
    np.testing.assert_array_equal(anchor, np.arange(seq.num_steps) % A)  # in turn
    for j in range(A):
        gaps = np.diff(seq.t[anchor == j])
        assert abs(1.0 / gaps.mean() - rate / A) < 0.01 * rate / A
        assert np.abs(gaps - A / rate).max() < jitter


def test_poll_schedule_cycles_over_tags_and_anchors():
    p = UwbParams(schedule="round_robin", poll_rate=40.0, poll_jitter=0.01)
    t, polled = poll_schedule(2.0, 2, 3, p, np.random.default_rng(0))
    assert len(t) in (80, 81) and (np.diff(t) > 0).all() and t.max() <= 2.0
    assert (polled.sum(axis=(1, 2)) == 1).all()
    k, i, j = np.nonzero(polled)
    np.testing.assert_array_equal(i[:6], [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(j[:6], [0, 1, 2, 0, 1, 2])
    with pytest.raises(ValueError, match="poll_jitter"):
        UwbParams(schedule="round_robin", poll_rate=50.0, poll_jitter=0.02)
    with pytest.raises(ValueError, match="schedule"):
        UwbParams(schedule="tdma")


def test_dropped_polls_drop():
    cfg = lossless(rover(duration=30.0))
    cfg["uwb"]["poll_drop"] = 0.3
    s = Simulator(cfg).sequence("train", 0)
    slots = int(30.0 * cfg["uwb"]["poll_rate"]) + 1
    kept = s.sequence.num_steps / slots
    assert abs(kept - 0.7) < 4 * np.sqrt(0.21 / slots)
    # A dropped exchange leaves its slot empty: the next step is a later slot.
    slot = np.round(s.sequence.t * cfg["uwb"]["poll_rate"]).astype(int)
    assert (np.diff(slot) >= 1).all() and (np.diff(slot) > 1).any()
    anchor = s.sequence.mask[:, 0].argmax(axis=1)
    np.testing.assert_array_equal(anchor, slot % s.sequence.num_anchors)


def test_labels_exist_for_every_step_and_read_back(tmp_path):
    out = run(
        compose_sim(
            [f"out={tmp_path / 'rover'}", "plot=false"]
            + [
                f"scene.splits.{s}.{k}={v}"
                for s in SPLITS
                for k, v in (("count", 1), ("duration", 6.0))
            ]
        )
    )
    splits = read_splits(out)
    assert splits["scene"] == "rover" and splits["test_seen"] == ["test_seen_000"]
    sim = Simulator(rover(duration=6.0, counts=(1, 1, 1, 1)))
    for name in ("train_000", "test_000", "test_seen_000"):
        seq = read_sequence(out / name, cache=False)
        mem = sim.sequence(*parse_name(name)).sequence
        for k in ("t", "ranges", "mask", "imu", "anchors_w"):
            np.testing.assert_array_equal(getattr(seq, k), getattr(mem, k), err_msg=k)
        assert seq.anchor_ids == mem.anchor_ids and seq.num_tags == 1
        lab = read_labels(out / name)
        np.testing.assert_array_equal(lab["t"], seq.t)  # one label row per step
        _, found = align_labels(lab, seq.t)
        assert found.all()
        assert (lab["num_ranges"] == 1).all()
        assert lab["num_anchors"].max() == seq.num_anchors  # heard in the last round
        assert len(read_range_labels(out / name)) == seq.num_steps
        info = seq.meta.extra["sim"]
        assert info["layout"] == ("unseen" if name == "test_000" else "seen")
        assert not seq.meta.planar and seq.meta.body_side == "below"


def compose_sim(overrides):
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        return compose(config_name="sim", overrides=["scene=rover", *overrides])


def test_unseen_layouts_are_new_and_seen_ones_are_the_train_layouts():
    sim = Simulator(rover(counts=(4, 3, 3, 5)))
    lay = {s: [sim.layout(s, i) for i in range(len(n))] for s, n in sim.names().items()}
    train = [x.anchors_w for x in lay["train"]]
    fresh = [x.anchors_w for x in lay["val"] + lay["test"]]
    assert len({x.layout_id for x in lay["train"]}) == 4  # one layout per train flight
    for i, a in enumerate(fresh):
        for b in train + fresh[:i]:
            assert a.shape != b.shape or np.abs(a - b).max() > 0.5
    for i, x in enumerate(lay["test_seen"]):  # flight i over train flight i's layout (cycled)
        assert x.layout_id == f"train_layout_{i % 4:03d}"
        np.testing.assert_array_equal(x.anchors_w, train[i % 4])
    assert {sim.layout_seen(s) for s in ("val", "test")} == {False}
    seq = sim.sequence("test_seen", 1).sequence
    np.testing.assert_array_equal(seq.anchors_w, sim.sequence("train", 1).sequence.anchors_w)
    assert seq.meta.extra["sim"]["layout_id"] == "train_layout_001"
    # A few fixed train layouts, and val/test over them with test_layouts: same.
    few = Simulator(rover(counts=(4, 3, 3, 1), layouts={"train": 2}, test_layouts="same"))
    ids = [few.layout(s, i).layout_id for s in ("train", "val", "test") for i in range(3)]
    assert set(ids) == {"train_layout_000", "train_layout_001"}
    np.testing.assert_array_equal(few.layout("train", 2).anchors_w, few.layout("val", 0).anchors_w)
    # A layout does not depend on the number of flights.
    np.testing.assert_array_equal(
        Simulator(rover(counts=(1, 1, 1, 1))).layout("test", 0).anchors_w, fresh[3]
    )


def test_layouts_meet_their_constraints():
    sim = Simulator(rover(counts=(20, 10, 10, 1)))
    p, polys = sim.layouts, [poly for poly, _ in sim.scene.obstacles]
    counts = set()
    for s in ("train", "val", "test"):
        for i in range(len(sim.names()[s])):
            lay = sim.layout(s, i)
            a = lay.anchors_w
            counts.add(len(a))
            assert p.count[0] <= len(a) <= p.count[1]
            d = np.linalg.norm(a[:, None, :2] - a[None, :, :2], axis=-1)
            assert d[np.triu_indices(len(a), 1)].min() >= p.min_spacing
            assert hull_area(a[:, :2]) >= p.min_area and np.ptp(a[:, 2]) >= p.min_height_spread
            assert (distance_to_polygons(a[:, :2], polys) >= p.clearance).all()
            assert len(set(lay.anchor_ids)) == len(a) and set(lay.anchor_ids) <= {
                f"a{j:02d}" for j in range(p.kit)
            }
            survey = np.linalg.norm(lay.anchors_surveyed_w - a, axis=1)
            assert 0 < survey.max() < 0.2
    assert len(counts) >= 4  # the count varies over 4-8


def test_ranges_use_each_flights_anchors_and_device_biases():
    sim = Simulator(rover())
    s = sim.sequence("test", 1)
    lay = sim.layout("test", 1)
    seq = s.sequence
    q = tag_positions_w(seq.gt_at_steps(), seq.tags_b)
    true = np.linalg.norm(q[:, :, None] - lay.anchors_w[None, None], axis=-1)
    np.testing.assert_allclose(true[seq.mask], s.ranges.true[seq.mask], atol=1e-5)
    np.testing.assert_array_equal(s.ranges.pair_bias[0], sim.pair_bias[:, lay.columns])
    assert sim.pair_bias.shape == (1, sim.layouts.kit)


def test_same_seed_same_data():
    cfg = rover()
    a, b = Simulator(cfg, seed=0), Simulator(cfg, seed=0)
    for split in ("train", "test", "test_seen"):
        x, y = a.sequence(split, 1).sequence, b.sequence(split, 1).sequence
        for k in ("t", "ranges", "mask", "imu", "gt", "anchors_w"):
            np.testing.assert_array_equal(getattr(x, k), getattr(y, k), err_msg=k)
    other = Simulator(cfg, seed=1)
    assert not np.array_equal(other.layout("test", 0).anchors_w, a.layout("test", 0).anchors_w)
    assert not np.array_equal(other.layout("train", 0).anchors_w, a.layout("train", 0).anchors_w)


def test_ground_vehicle_drives_clear_of_the_obstacles_and_its_imu_integrates_back():
    cfg = rover(duration=15.0)
    for k in list(cfg["imu"]):
        if k not in ("rate", "gravity"):
            cfg["imu"][k] = 0.0
    sim = Simulator(cfg)
    tr = cfg["trajectory"]
    polys = [poly for poly, _ in sim.scene.obstacles]
    for i in range(3):
        m = sim.sequence("train", i).motion
        t = np.linspace(0.0, 15.0, 1501)
        p = m.position(t)
        assert (distance_to_polygons(p[:, :2], polys) > 0.5).all()
        assert (np.abs(p[:, :2]) < 10.5).all()
        ground = sim.scene.terrain.height(p[:, :2]) + tr["height"]
        assert np.abs(p[:, 2] - ground).max() < 0.02 and np.ptp(p[:, 2]) > 0.01
        assert np.linalg.norm(m.velocity(t)[:, :2], axis=1).max() <= tr["max_speed"] + 1e-9
        z_b = m.rotation(t).apply([0.0, 0.0, 1.0])
        np.testing.assert_allclose(z_b, sim.scene.terrain.normal(p[:, :2]), atol=2e-3)
    s = sim.sequence("test", 0)
    seq, m = s.sequence, s.motion
    sel = (seq.imu_t >= 3.0) & (seq.imu_t <= 13.0)
    t = seq.imu_t[sel]
    p, _, _ = integrate_imu(
        t, seq.imu[sel], m.position(t[0]), m.velocity(t[0]), m.rotation(t[:1])[0]
    )
    assert np.linalg.norm(p - seq.gt[sel, :3], axis=1).max() < 0.01


def test_existing_scenes_keep_one_installation_and_synchronous_steps(tiny):
    sim = Simulator(tiny("indoor", duration=4.0))
    lay = sim.layout("test", 0)
    assert sim.layouts is None and sim.uwb.schedule == "synchronous"
    assert lay.anchors_w is sim.scene.anchors_w and lay.anchor_ids == sim.scene.anchor_ids
    seq = sim.sequence("test", 0).sequence
    assert "layout" not in seq.meta.extra["sim"] and seq.mask.sum(axis=(1, 2)).min() > 1
    assert "test_seen" not in sim.names()


def test_bad_layout_settings_are_refused(tiny):
    with pytest.raises(ValueError, match="layouts"):
        Simulator(load_scene_config("outdoor", {"test_layouts": "unseen"}))
    with pytest.raises(ValueError, match="test_layouts"):
        Simulator(rover(test_layouts="novel"))
    with pytest.raises(ValueError, match="count"):
        Simulator(rover(layouts={"count": [2, 9]}))
    with pytest.raises(ValueError, match="min_spacing"):
        Simulator(rover(layouts={"min_spacing": 100.0})).layout("test", 0)
    cfg = rover()
    cfg["splits"]["test_unseen"] = {"count": 1, "duration": 8.0}
    with pytest.raises(ValueError, match="unknown split"):
        Simulator(cfg)
    with pytest.raises(ValueError, match="no split"):
        split_names("indoor", "test_seen")


def test_labels_at_holds_the_latest_label():
    sim = Simulator(rover())
    lab = sim.sequence("test", 0).labels
    t = np.arange(0.0, 8.0, 0.1)
    held = labels_at(lab, t)
    np.testing.assert_array_equal(held["t"], t)
    k = np.searchsorted(lab["t"].to_numpy(), t + 1e-9, side="right") - 1
    k = np.maximum(k, 0)
    np.testing.assert_array_equal(held["num_anchors"], lab["num_anchors"].to_numpy()[k])
    np.testing.assert_array_equal(labels_at(lab, lab["t"].to_numpy()), lab)


def test_data_configs_test_unseen_and_seen_layouts():
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        unseen = compose(config_name="eval", overrides=["data=sim_rover"]).data
        seen = compose(config_name="eval", overrides=["data=sim_rover_seen"]).data
    assert list(unseen.test) == split_names("rover", "test")
    assert list(seen.test) == split_names("rover", "test_seen")
    assert list(seen.train) == list(unseen.train) == split_names("rover", "train")
    assert len(unseen.train) == 12 and len(unseen.val) == 4 and len(seen.test) == 4
    assert unseen.resample_hz == seen.resample_hz == 10.0


def test_resampled_steps_see_every_anchor(tmp_path):
    from nrio.sim.generate import write_dataset

    out = write_dataset(rover(duration=6.0, counts=(1, 1, 1, 1)), tmp_path / "r", plot=False)
    (seq,) = read_split(out, ["test_000"], cache=False, resample_hz=10.0)
    filled = seq.mask.any(axis=1).sum(axis=1)[5:]  # after the first polling cycle
    assert np.median(filled) == seq.num_anchors


def test_uls_report_runs_on_resampled_round_robin_steps(tmp_path):
    from nrio.sim.generate import generate_dataset
    from nrio.sim.report import uls_report

    cfg = rover(duration=6.0, counts=(1, 1, 1, 1))
    generate_dataset(cfg, tmp_path, plot=False)  # the report finds it in its cache root
    rows = uls_report(cfg, root=tmp_path, residuals=("range",))
    by = {r["subset"]: r for r in rows}
    assert 55 <= by["all"]["frames"] <= 61  # 6 s at 10 Hz
    assert np.isfinite(by["all"]["crlb"]) and by["all"]["filter"] < by["all"]["xyz"]
