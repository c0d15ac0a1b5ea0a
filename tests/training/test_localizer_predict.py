"""Trained models outside training: the streaming Localizer and nrio-predict, from checkpoints
of a tiny IR-ULSG run (synthetic 6-DoF sequences with an IMU)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from nrio.cli import predict, train
from nrio.config import config_dir
from nrio.config_schema import ConfigError
from nrio.data.folder import read_sequence, write_sequence
from nrio.data.steps import resample
from nrio.data.synthetic import make_sequence, round_robin
from nrio.localizer import Localizer, load_model
from nrio.training.online import run_online
from nrio.training.prepare import prepare_sequence, step_durations


def _train_overrides(root: Path) -> list[str]:
    return [
        "data=folder",
        f"data.root={root}",
        "data.train=[a]",
        "data.val=[b]",
        "data.test=[c]",
        "model=ir_ulsg",
        "model.inertial.hidden=8",
        "model.inertial.channels=8",
        "debug=smoke",
        "baselines={}",
        "range_bias=null",  # raw ranges here; with pair biases: tests/training/test_range_bias.py
    ]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("imu_data")
    for i, name in enumerate(("a", "b", "c")):
        seq = make_sequence(T=80, planar=False, noise=0.02, seed=i, name=name, with_imu=True)
        seq.imu[:, 2] += 9.81  # roughly level: gravity's reaction on the accelerometer
        write_sequence(seq, root / name)
    nogt = dataclasses.replace(read_sequence(root / "c"), name="c_nogt", gt_t=None, gt=None)
    write_sequence(nogt, root / "c_nogt")
    run_dir = tmp_path_factory.mktemp("run")
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("train", overrides=_train_overrides(root))
    metrics = train.run(cfg, run_dir)
    assert "ir_ulsg/test/ape_xyz_rmse" in metrics
    return root, run_dir / "checkpoints" / "last.ckpt"


def test_train_evaluates_with_the_rotation_correction_asked_for(trained, tmp_path):
    """``evaluate.rotation_correction=ranging``: the same training (same seed, same weights),
    online passes with the lever-arm yaw step: the checkpoint is the same, the test
    trajectory is not."""
    root, ckpt = trained
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose(
            "train", overrides=[*_train_overrides(root), "evaluate.rotation_correction=ranging"]
        )
    train.run(cfg, tmp_path)
    tum = Path("trajectories") / "ir_ulsg" / "test" / "c.tum"
    assert (tmp_path / tum).read_text() != (ckpt.parent.parent / tum).read_text()
    a, _ = load_model(ckpt)
    b, _ = load_model(tmp_path / "checkpoints" / "last.ckpt")
    assert all(
        torch.equal(x, y)
        for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True)
    )
    assert b.rotation_correction == "graph"  # the checkpoint keeps what it was trained with


def test_localizer_streams_the_same_poses_as_the_offline_pass(trained):
    root, ckpt = trained
    seq = read_sequence(root / "c")
    model, info = load_model(ckpt)
    assert model.name == "ir_ulsg" and model.uses_imu
    offline, _ = run_online(model, prepare_sequence(seq, info["prior_uls"]))
    loc = Localizer.from_checkpoint(ckpt, seq.anchors_w, seq.tags_b)
    np.testing.assert_allclose(stream(loc, seq), offline, atol=2e-4)
    assert loc.valid


def stream(loc: Localizer, seq) -> np.ndarray:
    """The poses [T, 7] of ``loc`` fed ``seq`` one step at a time, with its IMU samples."""
    dt = step_durations(seq.t)
    poses = []
    for k, t in enumerate(seq.t):
        lo = seq.t[k - 1] if k else t - dt[0]
        sel = (seq.imu_t > lo) & (seq.imu_t <= t)
        ranges = np.where(seq.mask[k], seq.ranges[k], np.nan)
        poses.append(loc.step(t, ranges, imu_t=seq.imu_t[sel], imu=seq.imu[sel]))
    return np.array(poses)


def test_localizer_assembles_asynchronous_ranges_as_the_offline_pass(trained):
    """One range at a time (round-robin polling): ``add`` gives the poses of the offline pass
    over the sequence resampled at the same rate."""
    root, ckpt = trained
    raw = round_robin(read_sequence(root / "c"), per_anchor_hz=10.0)
    # from the second poll on: the first step (t = 0.1 s) then holds every anchor, so that
    # both passes start from the ULS pose of their first step
    raw = raw.time_slice(1, len(raw))
    steps = resample(raw, hz=10.0, max_age_s=0.15)
    assert steps.mask[0].all()
    model, info = load_model(ckpt)
    offline, _ = run_online(model, prepare_sequence(steps, info["prior_uls"]))
    loc = Localizer.from_checkpoint(
        ckpt,
        raw.anchors_w,
        raw.tags_b,
        resample_hz=10.0,
        resample_max_age_s=0.15,
    )
    out, prev = [], -np.inf
    for k, t in enumerate(raw.t):
        sel = (raw.imu_t > prev) & (raw.imu_t <= t)
        out += loc.add(t, raw.ranges[k], raw.mask[k], imu_t=raw.imu_t[sel], imu=raw.imu[sel])
        prev = t
    out += loc.flush()
    np.testing.assert_allclose([s for s, _ in out], steps.t)
    np.testing.assert_allclose(np.array([p for _, p in out]), offline, atol=2e-4)
    with pytest.raises(ValueError, match="before the last input"):
        loc.add(raw.t[0], raw.ranges[0], raw.mask[0])


def test_localizer_add_needs_a_step_rate(trained):
    root, ckpt = trained
    seq = read_sequence(root / "c")
    loc = Localizer.from_checkpoint(ckpt, seq.anchors_w, seq.tags_b)
    with pytest.raises(ValueError, match="resample_hz"):
        loc.add(0.0, seq.ranges[0], seq.mask[0])


def test_localizer_rejects_wrong_shapes(trained):
    root, ckpt = trained
    seq = read_sequence(root / "c")
    loc = Localizer.from_checkpoint(ckpt, seq.anchors_w, seq.tags_b)
    with pytest.raises(ValueError, match="tags, anchors"):
        loc.step(0.0, np.ones((2, 2)))


def test_predict_on_new_sequences_with_and_without_ground_truth(trained, tmp_path):
    root, ckpt = trained
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose(
            "predict", overrides=[f"ckpt={ckpt}", f"data.root={root}", "data.test=[c,c_nogt]"]
        )
    metrics = predict.run(cfg, tmp_path)
    assert "ir_ulsg/test/c/ape_xyz_rmse" in metrics
    assert not any(k.startswith("ir_ulsg/test/c_nogt/") for k in metrics)
    assert json.loads((tmp_path / "metrics.json").read_text()) == metrics
    tum = tmp_path / "trajectories" / "ir_ulsg" / "test" / "c_nogt.tum"
    assert len(tum.read_text().splitlines()) == 80


def test_unreadable_checkpoint_is_a_clear_error(tmp_path):
    bad = tmp_path / "broken.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="broken.ckpt"):
        load_model(bad)
    with pytest.raises(FileNotFoundError, match="missing.ckpt"):
        load_model(tmp_path / "missing.ckpt")


def test_batched_online_pass_equals_one_by_one(trained):
    from nrio.training.online import run_online_many

    root, ckpt = trained
    model, info = load_model(ckpt)
    seqs = [read_sequence(root / n) for n in ("a", "b", "c")]
    seqs[1] = seqs[1].time_slice(0, 50)  # different lengths
    preps = [prepare_sequence(s, info["prior_uls"]) for s in seqs]
    many = run_online_many(model, preps)
    for prep, (poses, valid) in zip(preps, many, strict=True):
        ref, ref_valid = run_online(model, prep)
        np.testing.assert_allclose(poses, ref, rtol=1e-5, atol=1e-4)  # float32 over 80 steps
        np.testing.assert_array_equal(valid, ref_valid)


def test_online_pass_from_a_turned_start(trained):
    """``start_yaw_deg`` turns the start heading (bench/recovery.py): with a zero graph head
    (every step returns its prior, here the IMU's) the turned run starts 90 degrees off the
    plain one, at the same position."""
    from nrio.geometry.poses import quat_to_yaw
    from nrio.training.online import run_online_many

    root, ckpt = trained
    model, info = load_model(ckpt)
    model.measurement.net.head[-1].weight.data.zero_()
    model.measurement.net.head[-1].bias.data.zero_()
    prep = prepare_sequence(read_sequence(root / "a"), info["prior_uls"])
    (plain, valid), (turned, _) = (
        run_online_many(model, [prep], start_yaw_deg=d)[0] for d in (0.0, 90.0)
    )
    assert not valid[0] and valid[1]  # the run starts at the second step (an interval)
    np.testing.assert_allclose(turned[0], plain[0])  # before it: the ULS pose, not turned
    dyaw = np.degrees(quat_to_yaw(turned[1:4, 3:7]) - quat_to_yaw(plain[1:4, 3:7]))
    np.testing.assert_allclose((dyaw + 180) % 360 - 180, 90.0, atol=0.05)
    np.testing.assert_allclose(turned[1, :3], plain[1, :3], atol=1e-5)


def test_predict_with_another_rotation_correction(trained, tmp_path):
    """``rotation_correction=ranging`` runs the trained IR-ULSG with the lever-arm yaw step
    instead of its trained correction: other orientations; a bad value names the key."""
    root, ckpt = trained

    def predict_with(*extra):
        with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
            cfg = compose(
                "predict", overrides=[f"ckpt={ckpt}", f"data.root={root}", "data.test=[c]", *extra]
            )
        out = tmp_path / "_".join(extra or ("default",))
        predict.run(cfg, out)
        return (out / "trajectories" / "ir_ulsg" / "test" / "c.tum").read_text()

    assert predict_with("rotation_correction=ranging") != predict_with()
    with pytest.raises(
        ConfigError, match="rotation_correction: model ir_ulsg: rotation_correction must be"
    ):
        predict_with("rotation_correction=yaw")


def test_compare_groups_predict_runs_as_the_training_runs_they_passed(trained, tmp_path):
    """nrio-predict records the training run of its checkpoint, so that nrio-compare groups
    predictions over new flights by the training run's model and seed (not as a baseline), with
    the prediction's own overrides (``rotation_correction``) as part of the variant."""
    import shutil

    import yaml

    from nrio.evaluation import compare

    root, ckpt = trained
    for extra in ([], ["rotation_correction=ranging"]):
        with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
            cfg = compose(
                "predict",
                overrides=[f"ckpt={ckpt}", f"data.root={root}", "data.val=[b]", "splits=[val]"]
                + extra,
            )
        predict.run(cfg, tmp_path / "preds" / (extra[0] if extra else "as_trained"))
    seed = yaml.safe_load((ckpt.parent.parent / "config.yaml").read_text())["seed"]
    runs = [compare.read_run(p, split="val") for p in compare.find_runs([tmp_path / "preds"])]
    assert [(r.model, r.seed, r.status) for r in runs] == [("ir_ulsg", seed, "ok")] * 2
    rows, _ = compare.aggregate(runs, "val", ["ape_xyz_rmse"])
    assert {r.method for r in rows if r.kind == "model"} == {
        "ir_ulsg",
        "ir_ulsg rotation_correction=ranging",
    }
    assert not [r for r in rows if r.kind != "model"]
    # A checkpoint outside a training run: the model's name alone.
    loose = shutil.copy(ckpt, tmp_path / "loose.ckpt")
    assert compare.trained_run(loose, "ir_ulsg") == {
        "run": None,
        "scene": None,
        "model": "ir_ulsg",
        "seed": None,
        "overrides": [],
    }


@pytest.mark.parametrize("extra", [[], ["model.start_height_prior=true"]])
def test_a_learned_gain_run_trains_loads_and_streams_like_its_offline_pass(
    trained, tmp_path, extra
):
    """``model.correction_gain=learned``: the checkpoint rebuilds the gain's model (its process
    noise included), and the streaming Localizer carries its variance as the offline pass does;
    with the start height prior too, fitted on the train flight and carried by the checkpoint.
    The process noise is its own parameter group, without weight decay."""
    root, _ = trained
    overrides = [*_train_overrides(root), "model.correction_gain=learned", *extra]
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    metrics = train.run(cfg, tmp_path)
    assert np.isfinite(metrics["ir_ulsg/test/ape_xyz_rmse"])
    ckpt = tmp_path / "checkpoints" / "last.ckpt"
    model, info = load_model(ckpt)
    assert model.learned_gain
    saved = torch.load(ckpt, map_location="cpu", weights_only=False)
    torch.testing.assert_close(
        model.process_noise_raw, saved["state_dict"]["model.process_noise_raw"]
    )
    groups = saved["optimizer_states"][0]["param_groups"]
    assert [g["initial_lr"] for g in groups] == pytest.approx([1e-3, 1e-3])
    assert groups[1]["weight_decay"] == 0.0 and len(groups[1]["params"]) == 1
    assert model.start_height_prior == bool(extra)
    if extra:
        z = read_sequence(root / "a").gt_at_steps()[:, 2]
        torch.testing.assert_close(
            model.start_height, torch.tensor([z.mean(), z.std()], dtype=torch.float32)
        )
    seq = read_sequence(root / "c")
    offline, _ = run_online(model, prepare_sequence(seq, info["prior_uls"]))
    loc = Localizer.from_checkpoint(ckpt, seq.anchors_w, seq.tags_b)
    np.testing.assert_allclose(stream(loc, seq), offline, atol=2e-4)
