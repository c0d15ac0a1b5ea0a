import numpy as np
import pytest
import yaml

from nrio.data.folder import read_sequence, read_split
from nrio.geometry.poses import tag_positions_w
from nrio.sim import generate
from nrio.sim.generate import (
    Simulator,
    config_hash,
    ensure_dataset,
    generate_dataset,
    split_names,
    write_dataset,
    write_sim_sequence,
)
from nrio.sim.imu import integrate_imu
from nrio.sim.labels import read_imu_bias, read_labels, read_range_labels, read_splits


@pytest.mark.parametrize("scene", ["indoor", "outdoor", "tunnel"])
def test_same_seed_same_data_and_splits_differ(tiny, scene):
    cfg = tiny(scene, duration=12.0)
    a = Simulator(cfg, seed=0).sequence("test", 0).sequence
    b = Simulator(cfg, seed=0).sequence("test", 0).sequence
    for k in ("ranges", "mask", "imu", "gt", "anchors_w"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    other_seed = Simulator(cfg, seed=1).sequence("test", 0).sequence
    train = Simulator(cfg, seed=0).sequence("train", 0).sequence
    for other in (other_seed, train):
        assert np.abs(other.gt[:, :3] - a.gt[:, :3]).max() > 0.1
    # The installation is shared by the splits and fixed by the seed.
    np.testing.assert_array_equal(train.anchors_w, a.anchors_w)
    assert not np.array_equal(other_seed.anchors_w, a.anchors_w)


def test_a_sequence_does_not_depend_on_the_number_of_sequences(tiny):
    one, three = tiny("outdoor", duration=8.0, count=1), tiny("outdoor", duration=8.0, count=3)
    a = Simulator(one).sequence("test", 0).sequence
    b = Simulator(three).sequence("test", 0).sequence
    np.testing.assert_array_equal(a.ranges, b.ranges)
    assert Simulator(three).names()["val"] == ["val_000", "val_001", "val_002"]
    assert split_names("tunnel", "train") == [f"train_{i:03d}" for i in range(8)]


def test_sequence_contents_are_consistent(tiny):
    sim = Simulator(tiny("tunnel", duration=20.0))
    s = sim.sequence("test", 0)
    seq = s.sequence
    assert seq.num_anchors == 36 and seq.num_tags == 4 and not seq.meta.planar
    assert seq.t[1] - seq.t[0] == pytest.approx(1 / sim.uwb.rate)
    assert seq.imu_t[1] - seq.imu_t[0] == pytest.approx(1 / sim.imu.rate)
    assert seq.meta.extra["sim"]["scene"] == "tunnel"
    # Ranges come from the true anchors and the ground truth through the lever arms.
    q = tag_positions_w(seq.gt_at_steps(), seq.tags_b)
    true = np.linalg.norm(q[:, :, None] - sim.scene.anchors_w[None, None], axis=-1)
    np.testing.assert_allclose(true[seq.mask], s.ranges.true[seq.mask], atol=1e-5)
    assert (true[seq.mask] <= sim.uwb.max_range + 1e-6).all()
    # Labels: anchors counted per step, and the scripted window with one anchor left.
    lab = s.labels
    np.testing.assert_array_equal(lab["num_anchors"], seq.mask.any(axis=1).sum(axis=1))
    assert lab["missing_window"].sum() == 60 and lab["few_anchors"].sum() == 20
    assert lab.loc[lab["few_anchors"], "num_anchors"].max() <= 1
    assert lab.loc[~lab["missing_window"], "num_anchors"].median() >= 5
    # The anchor set switches as the drone flies: different anchors at the start and end.
    first, last = seq.mask[:10].any(axis=(0, 1)), seq.mask[-10:].any(axis=(0, 1))
    assert first.sum() >= 3 and last.sum() >= 3


def test_train_sequences_lose_a_third_of_the_anchors(tiny):
    cfg = tiny("tunnel", duration=60.0)
    cfg["uwb"]["max_range"] = 1000.0  # every anchor in range: count only the scripted losses
    cfg["uwb"]["packet_loss"] = 0.0
    for kind in cfg["uwb"]["nlos"].values():
        kind["loss"] = 0.0
    s = Simulator(cfg).sequence("train", 0)
    off = ~s.sequence.mask.any(axis=1)
    assert abs(off.mean() - 0.3) < 0.08
    assert not s.labels["missing_window"].any()


def test_noiseless_imu_of_a_generated_flight_integrates_back(tiny):
    cfg = tiny("tunnel", duration=15.0)
    for k in list(cfg["imu"]):
        if k not in ("rate", "gravity"):
            cfg["imu"][k] = 0.0
    s = Simulator(cfg).sequence("test", 0)
    seq, m = s.sequence, s.motion
    sel = (seq.imu_t >= 3.0) & (seq.imu_t <= 13.0)
    t = seq.imu_t[sel]
    p, _, _ = integrate_imu(
        t, seq.imu[sel], m.position(t[0]), m.velocity(t[0]), m.rotation(t[:1])[0]
    )
    assert np.linalg.norm(p - seq.gt[sel, :3], axis=1).max() < 0.01


def test_written_sequence_reads_back_with_its_labels(tiny, tmp_path):
    s = Simulator(tiny("outdoor", duration=10.0)).sequence("val", 0)
    d = write_sim_sequence(s, tmp_path / "val_000")
    back = read_sequence(d, cache=False)
    for k in ("t", "ranges", "mask", "imu_t", "imu", "gt_t", "anchors_w", "tags_b"):
        np.testing.assert_array_equal(getattr(back, k), getattr(s.sequence, k), err_msg=k)
    np.testing.assert_allclose(back.gt, s.sequence.gt, atol=1e-8)
    assert back.meta.extra["sim"] == s.sequence.meta.extra["sim"]
    lab = read_labels(d)
    assert lab["inside_hull"].dtype == bool
    for c in s.labels.columns:
        np.testing.assert_array_equal(lab[c].to_numpy(), s.labels[c].to_numpy(), err_msg=c)
    rl = read_range_labels(d)
    k, i, j = np.nonzero(s.sequence.mask)
    assert len(rl) == len(k)
    np.testing.assert_allclose(rl["true_range"], s.ranges.true[k, i, j], atol=1e-4)
    np.testing.assert_array_equal(rl["nlos"], s.ranges.nlos[k, i, j])
    bias = read_imu_bias(d)
    np.testing.assert_allclose(bias.iloc[:, 1:].to_numpy(), s.imu_bias, atol=1e-7)


def test_ensure_dataset_generates_once_into_the_cache(tiny, tmp_path, monkeypatch):
    cfg = tiny("indoor", duration=6.0)
    monkeypatch.setenv("NRIO_CACHE_DIR", str(tmp_path / "cache"))
    root = ensure_dataset(cfg)
    assert root == tmp_path / "cache" / "sim" / config_hash(cfg, 0)
    splits = read_splits(root)
    assert splits["train"] == ["train_000"] and splits["test"] == ["test_000"]
    assert (root / "scene.png").stat().st_size > 10_000
    assert yaml.safe_load((root / "scene.yaml").read_text()) == cfg
    seqs = read_split(root, splits["train"] + splits["val"] + splits["test"])
    assert [s.name for s in seqs] == ["train_000", "val_000", "test_000"]
    assert not list(root.parent.glob(".*tmp*"))  # no temporary directory left behind

    def boom(*a, **k):
        raise AssertionError("regenerated a cached dataset")

    monkeypatch.setattr(generate, "_write_all", boom)
    assert ensure_dataset(cfg) == root
    assert generate_dataset(cfg, tmp_path / "cache" / "sim") == root
    with pytest.raises(AssertionError, match="regenerated"):
        ensure_dataset(cfg, seed=1)  # another seed is another dataset


def test_write_dataset_protects_other_directories(tiny, tmp_path):
    cfg = tiny("outdoor", duration=4.0)
    out = write_dataset(cfg, tmp_path / "ds", plot=False)
    stamp = (out / "test_000" / "ranges.csv").stat().st_mtime_ns
    assert write_dataset(cfg, out, plot=False) == out  # same dataset: nothing to do
    assert (out / "test_000" / "ranges.csv").stat().st_mtime_ns == stamp
    other = tiny("outdoor", duration=5.0)
    with pytest.raises(FileExistsError, match="overwrite"):
        write_dataset(other, out, plot=False)
    write_dataset(other, out, plot=False, overwrite=True)
    assert read_splits(out)["hash"] == config_hash(other, 0)
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="refusing"):
        write_dataset(other, foreign, plot=False, overwrite=True)
    assert (foreign / "notes.txt").read_text() == "keep me"


def test_bad_split_settings_are_refused(tiny):
    cfg = tiny("outdoor")
    cfg["splits"]["train"]["anchor_loss"] = "sometimes"
    with pytest.raises(ValueError, match="anchor_loss"):
        Simulator(cfg)
    with pytest.raises(ValueError, match="split"):
        Simulator(tiny("outdoor")).sequence("holdout", 0)
