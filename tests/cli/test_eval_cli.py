"""Configs compose; nrio-eval runs end to end on a tiny dataset (and through its console script)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from nrio.cli.eval import run
from nrio.config import config_dir
from nrio.data.folder import write_sequence
from nrio.data.synthetic import make_sequence

CONF = Path(config_dir())
GROUPS = sorted(p.name for p in CONF.iterdir() if p.is_dir() and p.name in ("data", "method"))


@pytest.fixture
def tiny_dataset(tmp_path) -> Path:
    root = tmp_path / "dataset"
    for i, name in enumerate(("a", "b", "c")):
        write_sequence(make_sequence(T=40, planar=True, noise=0.02, seed=i, name=name), root / name)
    return root


def _compose(overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("eval", overrides=overrides, return_hydra_config=False)


@pytest.mark.parametrize("group", GROUPS)
def test_every_config_of_every_group_composes(group, tiny_dataset):
    for yaml_file in sorted((CONF / group).glob("*.yaml")):
        overrides = [f"{group}={yaml_file.stem}"]
        if group == "data" and yaml_file.stem == "folder":
            overrides.append(f"data.root={tiny_dataset}")
        cfg = _compose(overrides)
        if group == "method":
            assert instantiate(cfg.method).name == yaml_file.stem
        elif yaml_file.stem.startswith("sim_"):  # the root would generate the scene: names only
            assert cfg.data.train and cfg.data.test
        else:
            assert Path(cfg.data.root).is_dir()


@pytest.mark.parametrize("method", ["uls", "uls_calib"])
def test_eval_run_writes_metrics(tmp_path, tiny_dataset, method):
    cfg = _compose(
        [
            f"method={method}",
            "data=folder",
            f"data.root={tiny_dataset}",
            "data.train=[a]",
            "data.val=[b]",
            "data.test=[c]",
        ]
    )
    metrics = run(cfg, tmp_path / "run")
    on_disk = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert on_disk == metrics
    assert f"{method}/test/ape_xy_rmse" in metrics and f"{method}/val/b/ape_xy_rmse" in metrics
    assert metrics[f"{method}/test/ape_xy_rmse"] < 0.1
    assert (tmp_path / "run" / "trajectories" / method / "test" / "c.tum").is_file()


def test_eval_rejects_unknown_split(tmp_path, tiny_dataset):
    cfg = _compose(["data=folder", f"data.root={tiny_dataset}", "splits=[tset]"])
    with pytest.raises(ValueError, match="tset"):
        run(cfg, tmp_path)


def test_console_script_hydra_run_dir(tmp_path, tiny_dataset):
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "nrio.cli.eval",
            "method=uls",
            "data=folder",
            f"data.root={tiny_dataset}",
            "data.test=[c]",
            "data.val=[b]",
            f"hydra.run.dir={out}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "uls" in proc.stdout and (out / "metrics.json").is_file()


def test_console_script_bad_data_exits_with_message(tmp_path, tiny_dataset):
    (tiny_dataset / "c" / "ranges.csv").write_text("t,tag_id,anchor_id\n0,t0,a0\n")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "nrio.cli.eval",
            "data=folder",
            f"data.root={tiny_dataset}",
            "data.test=[c]",
            "data.val=[]",
            f"hydra.run.dir={tmp_path / 'out'}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert (
        "ranges.csv" in proc.stderr + proc.stdout and "missing column" in proc.stderr + proc.stdout
    )
