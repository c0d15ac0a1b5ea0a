"""Deterministic resume: a run killed mid-epoch and resumed with ``ckpt_path=last`` ends with the
weights and metrics of an uninterrupted run, bit for bit (CPU, deterministic settings)."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import pytest
import torch
from hydra import compose, initialize_config_dir

import nrio.cli.train as train_cli
from datamodules.windows import EpochShuffleSampler
from nrio.config import config_dir
from nrio.data.synthetic import tiny_dataset_overrides, write_tiny_dataset
from nrio.training.checkpoint_io import load_checkpoint
from nrio.training.resume import RNGStateCallback, capture_rng_state, restore_rng_state

# 2 epochs of 4 batches; step checkpoints after steps 3 and 6 (mid-epoch 0 and mid-epoch 1),
# last.ckpt after epoch 0's validation (step 4). A kill before step k resumes from:
KILLS = {
    4: 3,  # step.ckpt, mid-epoch 0: the position within an epoch
    5: 4,  # last.ckpt, end of epoch 0: the next epoch starts at its beginning
    7: 6,  # step.ckpt, mid-epoch 1: the order of a later epoch, position and RNGs at once
}
EVERY = 3


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("resume")
    write_tiny_dataset(root)
    return root


@pytest.fixture(autouse=True)
def _keep_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def _cfg(root: Path, *extra: str):
    over = [
        *tiny_dataset_overrides(root),
        "debug=smoke",
        "threads=1",
        "trainer.max_epochs=2",
        "trainer.limit_train_batches=4",
        "windows.stride=4",  # 30 windows of sequence a: 7 batches of 4, 4 used per epoch
        f"callbacks.step_checkpoint.every_n_train_steps={EVERY}",
        "baselines.uls=null",
        "baselines.uls_calib=null",
        "baselines.uls_knn=null",
        "evaluate.splits=[val]",
        *extra,
    ]
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        return compose("train", overrides=over)


class Killed(Exception):
    pass


class KillBeforeStep(L.Callback):
    """Stands for a kill: raises when the optimiser step ``step`` (1-based) would start."""

    def __init__(self, step: int):
        self.step = step

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step == self.step - 1:
            raise Killed(f"killed before step {self.step}")


def _killed_then_resumed(root: Path, run_dir: Path, monkeypatch, kill: int, *extra: str) -> dict:
    build = train_cli.build

    def build_with_kill(cfg):
        dm, module, trainer = build(cfg)
        trainer.callbacks.append(KillBeforeStep(kill))
        return dm, module, trainer

    monkeypatch.setattr(train_cli, "build", build_with_kill)
    with pytest.raises(Killed):
        train_cli.run(_cfg(root, *extra), run_dir)
    monkeypatch.setattr(train_cli, "build", build)
    step = load_checkpoint(train_cli.newest_valid_checkpoint(run_dir / "checkpoints"))
    assert step["global_step"] == KILLS[kill]
    return train_cli.run(_cfg(root, "ckpt_path=last", *extra), run_dir)


def _model_metrics(metrics: dict) -> dict:
    return {
        k: v
        for k, v in metrics.items()
        if k.startswith("ulsg/") and not k.endswith(("wall_s", "total_s", "frames_per_s"))
    }


def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(run_dir / "checkpoints" / "last.ckpt")["state_dict"]


def _identical(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def uninterrupted(root, tmp_path_factory):
    n = torch.get_num_threads()
    run_dir = tmp_path_factory.mktemp("uninterrupted")
    metrics = train_cli.run(_cfg(root), run_dir)
    torch.set_num_threads(n)
    ckpt = load_checkpoint(run_dir / "checkpoints" / "last.ckpt")
    assert ckpt["global_step"] == 8 and ckpt["epoch"] == 1
    return metrics, _weights(run_dir)


def test_last_ckpt_is_the_newest_epoch_when_the_best_is_older(root, tmp_path):
    # Lightning >= 2.6 writes save_last's copy only when a best checkpoint is written: with a
    # best that never improves after epoch 0, last.ckpt stayed at epoch 0 (callbacks.
    # last_checkpoint writes it after every epoch since)
    n = torch.get_num_threads()
    train_cli.run(
        _cfg(root, "callbacks.checkpoint.monitor=epoch", "callbacks.checkpoint.mode=min"), tmp_path
    )
    torch.set_num_threads(n)
    best = load_checkpoint(tmp_path / "checkpoints" / "best.ckpt")
    last = load_checkpoint(tmp_path / "checkpoints" / "last.ckpt")
    assert (best["epoch"], best["global_step"]) == (0, 4)
    assert (last["epoch"], last["global_step"]) == (1, 8)


@pytest.mark.parametrize("kill", sorted(KILLS))
def test_killed_and_resumed_run_ends_like_an_uninterrupted_one(
    kill, root, uninterrupted, tmp_path, monkeypatch
):
    metrics_a, weights_a = uninterrupted
    metrics_b = _killed_then_resumed(root, tmp_path, monkeypatch, kill)
    assert load_checkpoint(tmp_path / "checkpoints" / "last.ckpt")["global_step"] == 8
    assert _identical(weights_a, _weights(tmp_path))
    assert _model_metrics(metrics_b) == _model_metrics(metrics_a)
    assert (tmp_path / "checkpoints" / "best.ckpt").is_file()


def test_a_run_with_the_weights_average_resumes_like_an_uninterrupted_one(
    root, tmp_path, monkeypatch
):
    # callbacks.ema (experiment=tunnel model=ir_ulsg's default): the checkpoints' state_dict is
    # the average, the raw weights and the average's count travel beside it; a resume from the
    # mid-epoch step.ckpt must go on with both
    ema = "callbacks.ema.decay=0.5"
    n = torch.get_num_threads()
    metrics_a = train_cli.run(_cfg(root, ema), tmp_path / "a")
    torch.set_num_threads(n)
    metrics_b = _killed_then_resumed(root, tmp_path / "b", monkeypatch, 7, ema)
    a = load_checkpoint(tmp_path / "a" / "checkpoints" / "last.ckpt")
    b = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.ckpt")
    assert int(b["averaging_state"]["n_averaged"]) == int(a["averaging_state"]["n_averaged"]) == 8
    assert _identical(a["current_model_state"], b["current_model_state"])  # the raw weights
    assert _identical(a["state_dict"], b["state_dict"])  # the average
    assert not _identical(a["state_dict"], a["current_model_state"])
    assert _model_metrics(metrics_b) == _model_metrics(metrics_a)


def test_without_the_rng_states_the_resumed_run_diverges(
    root, uninterrupted, tmp_path, monkeypatch
):
    """The test above can fail: resuming without `RNGStateCallback` draws other start-pose
    noise and augmentations for the redone steps, and the weights differ."""
    _, weights_a = uninterrupted
    _killed_then_resumed(root, tmp_path, monkeypatch, 7, "~callbacks.rng_state")
    assert not _identical(weights_a, _weights(tmp_path))


def test_epoch_order_is_a_pure_function_of_seed_and_epoch():
    s = EpochShuffleSampler(50, seed=3)
    s.set_epoch(2)
    order = list(s)
    assert sorted(order) == list(range(50))
    fresh = EpochShuffleSampler(50, seed=3, epoch=2)
    assert list(fresh) == order == list(s)  # no hidden generator state between iterations
    s.set_epoch(1)
    assert list(s) != order
    assert list(EpochShuffleSampler(50, seed=4, epoch=2)) != order


def test_rng_states_round_trip_through_a_weights_only_load(tmp_path):
    import random

    import numpy as np

    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)
    np.random.normal()  # a cached Gaussian in numpy's state
    cb = RNGStateCallback()
    torch.save(cb.state_dict(), tmp_path / "s.pt")
    expected = (torch.rand(3), np.random.rand(3), random.random())
    torch.rand(5), np.random.rand(5), random.random()  # move on
    state = torch.load(tmp_path / "s.pt", weights_only=True)
    restore_rng_state(state["ranks"][0])
    again = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(expected[0], again[0])
    assert np.array_equal(expected[1], again[1]) and expected[2] == again[2]
    assert set(capture_rng_state()) >= {"torch", "numpy", "python"}
