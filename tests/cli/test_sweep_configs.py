"""Sweep configs: the Optuna search composes; a joblib multirun of two tiny runs feeds
nrio-compare. Both need the `sweep` extra (skipped without it)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from hydra import compose, initialize_config_dir

from nrio.config import config_dir
from nrio.data.synthetic import write_tiny_dataset
from nrio.evaluation.compare import compare


def test_optuna_sweep_config_composes():
    pytest.importorskip("hydra_plugins.hydra_optuna_sweeper")
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose(
            "train", overrides=["sweep=optuna_lr_width", "model=ug"], return_hydra_config=True
        )
    assert cfg.hydra.sweeper._target_.endswith("OptunaSweeper")
    assert cfg.optimized_metric == "ug/val/ape_xy_rmse"
    assert set(cfg.hydra.sweeper.params) == {"optimizer.lr", "model.graph_net.hidden"}
    assert cfg.hydra.sweeper.direction == "minimize"


@pytest.mark.slow  # ~45 s on 2 cores: two processes each import torch and train a tiny model
def test_joblib_multirun_then_compare(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    data = write_tiny_dataset(tmp_path / "data")
    sweep = tmp_path / "multirun"
    cmd = [
        sys.executable,
        "-m",
        "nrio.cli.train",
        "-m",
        *data,
        "debug=smoke",
        "logger=tensorboard",
        "threads=1",
        "seed=0,1",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        f"hydra.sweep.dir={sweep}",
    ]
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rep = compare([sweep], tmp_path / "out", plots=False)
    assert [r.status for r in rep.runs] == ["ok", "ok"]
    assert sorted(r.seed for r in rep.runs) == [0, 1]
    wide = pd.read_csv(tmp_path / "out" / "compare.csv")
    model = wide[wide["kind"] == "model"]
    assert list(model["method"]) == ["ulsg"] and model["test/ape_xy_rmse/n"].item() == 2
    # every run logs to TensorBoard under the sweep directory (`tensorboard --logdir` on it)
    for r in rep.runs:
        assert list(Path(r.path, "tensorboard").rglob("events.out.tfevents.*")), r.path
