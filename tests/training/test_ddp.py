"""Multi-process training through Lightning's DDP: ``trainer=ddp_cpu`` (2 processes, gloo)
reaches the metrics of a single-process run with the same global batch.

Not bit-identical, by construction and by design of the comparison: with the training noise
switched off (start-pose noise, augmentations) both runs see the same windows in the same global
batches (rank r takes every other window of the epoch's permutation) and take the same optimiser
steps, but the gradient is averaged over 2 x 4 windows by an all-reduce instead of over 8 windows
in one sum, so float32 rounding differs. Measured on this config: max |dw| = 1.4e-6 and metrics
within 7.5e-7 relative. The tolerances (1e-5 absolute on the weights, 1e-4 relative on the
metrics) sit between that and what another batch composition does to the same 6 steps (other
windows per step, e.g. Lightning's own sharding with its shuffle, or a global batch of 4
instead of 8): max |dw| = 5e-3 and metrics 20-50 % apart.
(With the noise on, each rank draws its own noise for its 4 windows, so the runs differ like two
seeds would; equivalence then only holds statistically.)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from nrio.data.synthetic import tiny_dataset_overrides, write_tiny_dataset
from nrio.training.checkpoint_io import load_checkpoint

NO_NOISE = [
    "augment.anchor_dropout=null",
    "augment.range_noise=null",
    "augment.imu_bias=null",
    "module.init_pos_sigma=0",
    "module.init_yaw_sigma_deg=0",
    "module.init_vel_sigma=0",
    "module.init_uls_prob=0",
]


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ddp")
    write_tiny_dataset(root)
    return root


def _train(root: Path, run_dir: Path, *extra: str) -> dict:
    """``nrio-train`` as a user runs it (Lightning's DDP launcher re-runs this command line)."""
    cmd = [
        sys.executable,
        "-m",
        "nrio.cli.train",
        *tiny_dataset_overrides(root),
        "logger=none",
        "model.graph_net.hidden=16",
        "model.graph_net.heads=2",
        "windows.window=4",
        "windows.stride=4",  # 30 windows: 3 global batches of 8 per epoch
        "windows.val_window=8",
        "trainer.max_epochs=2",
        "trainer.limit_val_batches=2",
        "trainer.enable_progress_bar=false",
        "baselines.uls=null",
        "baselines.uls_calib=null",
        "baselines.uls_knn=null",
        "evaluate.splits=[val]",
        f"hydra.run.dir={run_dir}",
        *NO_NOISE,
        *extra,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads((run_dir / "metrics.json").read_text())


def _model_metrics(metrics: dict) -> dict:
    return {
        k: v
        for k, v in metrics.items()
        if k.startswith("ulsg/") and not k.endswith(("wall_s", "total_s", "frames_per_s"))
    }


def test_ddp_cpu_matches_a_single_process_run_with_the_same_global_batch(root, tmp_path):
    single = _train(root, tmp_path / "single", "windows.batch_size=8")
    ddp = _train(root, tmp_path / "ddp", "trainer=ddp_cpu", "windows.batch_size=4")
    ck_single = load_checkpoint(tmp_path / "single" / "checkpoints" / "last.ckpt")
    ck_ddp = load_checkpoint(tmp_path / "ddp" / "checkpoints" / "last.ckpt")
    assert ck_single["global_step"] == ck_ddp["global_step"] == 6  # 2 epochs of 3 steps
    a, b = _model_metrics(single), _model_metrics(ddp)
    assert a.keys() == b.keys() and a
    for k in a:
        assert b[k] == pytest.approx(a[k], rel=1e-4, abs=1e-6), k
    w_single, w_ddp = ck_single["state_dict"], ck_ddp["state_dict"]
    assert w_single.keys() == w_ddp.keys()
    diff = max((w_single[k] - w_ddp[k]).abs().max().item() for k in w_single)
    assert diff < 1e-5, diff
    # the second process ran (its Hydra log) and its RNG states went into the checkpoint
    assert (tmp_path / "ddp" / "train_ddp_process_1.log").is_file()
    assert len(ck_ddp["callbacks"]["RNGStateCallback"]["ranks"]) == 2


def test_rank_shards_make_up_the_single_process_batches():
    from datamodules.windows import EpochShuffleSampler

    one = list(EpochShuffleSampler(31, seed=5, epoch=3))
    shards = [list(EpochShuffleSampler(31, seed=5, epoch=3, rank=r, world_size=2)) for r in (0, 1)]
    assert len(shards[0]) == len(shards[1]) == 15  # the tail is cut to a multiple of 2
    for j in range(15 // 4):  # global batch j of 8 = rank 0's batch j of 4 + rank 1's
        local = shards[0][4 * j : 4 * j + 4] + shards[1][4 * j : 4 * j + 4]
        assert sorted(local) == sorted(one[8 * j : 8 * j + 8])
