import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from nrio.cli.sim import run
from nrio.config import config_dir
from nrio.data.folder import read_split
from nrio.sim.labels import read_labels, read_splits
from nrio.sim.report import format_rows, uls_report


def compose_sim(overrides):
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        return compose(config_name="sim", overrides=overrides)


def tiny_overrides(duration=6.0):
    return [
        f"scene.splits.{s}.{k}={v}"
        for s in ("train", "val", "test")
        for k, v in (("count", 1), ("duration", duration))
    ]


def test_default_config_is_the_tunnel_and_needs_an_output():
    cfg = compose_sim([])
    assert cfg.scene.name == "tunnel" and cfg.seed == 0 and cfg.plot
    with pytest.raises(Exception, match="out"):
        OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)


@pytest.mark.parametrize("scene", ["indoor", "outdoor"])
def test_nrio_sim_writes_a_readable_dataset(scene, tmp_path):
    cfg = compose_sim([f"scene={scene}", "seed=3", f"out={tmp_path / scene}", *tiny_overrides()])
    out = run(cfg)
    splits = read_splits(out)
    assert splits["scene"] == scene and splits["seed"] == 3
    names = splits["train"] + splits["val"] + splits["test"]
    seqs = read_split(out, names)
    assert [s.name for s in seqs] == ["train_000", "val_000", "test_000"]
    assert all(s.has_imu and s.has_gt for s in seqs)
    assert (out / "scene.png").stat().st_size > 10_000
    assert len(read_labels(out / "test_000")) == seqs[2].num_steps


def test_tunnel_cli_with_windows(tmp_path):
    over = [
        *tiny_overrides(12.0),
        "scene.anchor_loss.windows.count=1",
        "scene.anchor_loss.windows.margin=2.0",
        "scene.anchor_loss.windows.duration=6.0",
        "scene.anchor_loss.windows.few.duration=2.0",
        "plot=false",
    ]
    out = run(compose_sim([f"out={tmp_path / 'tunnel'}", *over]))
    lab = read_labels(out / "test_000")
    assert lab["missing_window"].any() and lab["few_anchors"].any()
    assert not (out / "scene.png").exists()


def test_uls_report_splits_inside_and_outside_the_hull(tiny, tmp_path):
    cfg = tiny("outdoor", duration=30.0)
    rows = uls_report(cfg, root=tmp_path, residuals=("range",))
    by = {r["subset"]: r for r in rows}
    assert {"all", "inside_hull", "outside_hull"} <= set(by) and "normal" not in by  # = all
    assert by["inside_hull"]["frames"] + by["outside_hull"]["frames"] == by["all"]["frames"]
    # ULS suffers outside the anchors' hull.
    assert by["outside_hull"]["xy"] > by["inside_hull"]["xy"]
    # ... where the geometry is worse: a larger bound (ULS, biased there, may even beat it).
    assert by["outside_hull"]["crlb"] > 3 * by["inside_hull"]["crlb"]
    assert all(np.isfinite(r["crlb"]) and np.isfinite(r["ratio"]) for r in rows)
    # The causal bound: worse outside the hull, worse again without the pair biases, and
    # below what ULS reaches frame by frame.
    assert by["outside_hull"]["filter"] > by["inside_hull"]["filter"]
    assert all(r["filter_nocal"] > r["filter"] for r in rows)
    assert by["all"]["filter"] < by["all"]["xyz"]
    assert "outside_hull" in format_rows(rows)
