"""nrio-train: every config composes; a tiny CPU smoke run of each variant writes its outputs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from nrio.cli.train import build, run
from nrio.config import config_dir
from nrio.config_schema import ConfigError
from nrio.data.synthetic import tiny_dataset_overrides, write_tiny_dataset

CONF = Path(config_dir())
GROUPS = [
    "model",
    "loss",
    "optimizer",
    "scheduler",
    "trainer",
    "logger",
    "callbacks",
    "experiment",
    "debug",
    "data",
]


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("tiny")
    write_tiny_dataset(root)
    return root


def _compose(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("train", overrides=overrides)


def _tiny(root: Path, *extra: str) -> list[str]:
    return [*tiny_dataset_overrides(root), "debug=smoke", *extra]


@pytest.mark.parametrize("group", GROUPS)
def test_every_yaml_of_every_group_composes_and_instantiates(group, tiny_root, tmp_path):
    for yaml_file in sorted((CONF / group).glob("*.yaml")):
        if group == "model" and yaml_file.parent.name != "model":
            continue
        over = [f"{group}={yaml_file.stem}"]
        if group == "data" and yaml_file.stem == "folder":
            over.append(f"data.root={tiny_root}")
        if group != "data":
            over = _tiny(tiny_root, *over)
        cfg = _compose(over)
        cfg.paths.run_dir = str(tmp_path)
        if group == "data":
            if yaml_file.stem.startswith("sim_"):  # the root would generate the scene
                assert cfg.data.train and cfg.data.test
            else:
                assert Path(cfg.data.root).is_dir()
            continue
        dm, module, trainer = build(cfg)
        assert module.model.name == cfg.model.name
        for b in cfg.baselines.values():
            instantiate(b)


@pytest.mark.parametrize("variant", ["ug", "ulsg"])
def test_smoke_run_of_each_variant(variant, tiny_root, tmp_path):
    cfg = _compose(_tiny(tiny_root, f"model={variant}", "logger=tensorboard"))
    metrics = run(cfg, tmp_path)
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk == metrics
    for key in (
        f"{variant}/test/ape_xy_rmse",
        f"{variant}/val/b/ape_xy_rmse",
        "uls/test/ape_xy_rmse",
        "uls_calib/test/ape_xy_rmse",
    ):
        assert key in metrics, key
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()
    assert (tmp_path / "trajectories" / variant / "test" / "c.tum").is_file()
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert (tmp_path / "config.yaml").read_text().startswith("# git commit:")


def test_an_evaluation_rotation_correction_the_variant_cannot_take_fails_before_training(
    tiny_root, tmp_path
):
    cfg = _compose(_tiny(tiny_root, "model=ug", "evaluate.rotation_correction=ranging"))
    with pytest.raises(ConfigError, match="evaluate.rotation_correction: .*needs an IMU variant"):
        run(cfg, tmp_path)
    assert not (tmp_path / "checkpoints").exists()  # nothing was trained


@pytest.mark.parametrize(
    "backend, message",
    [
        ("nope", "unknown torch.compile backend 'nope'"),
        ("inductor", "no C\\+\\+ compiler was found"),
    ],
)
def test_a_compiled_step_that_cannot_run_fails_before_training(
    backend, message, tiny_root, tmp_path, monkeypatch
):
    """``module.compile``: an unknown backend, or inductor on a machine without a C++ compiler,
    is a config error naming the key, before any work (not a traceback at the first batch)."""
    import shutil

    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr(shutil, "which", lambda name: None)  # no compiler on the PATH
    over = ["model=ulsg", "module.compile=true", f"module.compile_backend={backend}"]
    cfg = _compose(_tiny(tiny_root, *over))
    with pytest.raises(ConfigError, match=f"module.compile_backend: .*{message}"):
        run(cfg, tmp_path)
    assert not (tmp_path / "checkpoints").exists()  # nothing was trained
