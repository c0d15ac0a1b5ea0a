"""The training callbacks.

DivergenceStop: a run whose validation error stays far above its best stops, says so in the
log and in metrics.json, and keeps its best checkpoint; a run that only wobbles does not stop.
EpochSummary: each line shows its own epoch's figures.
weight_ema (callbacks.ema): off by default; on, it leaves the training as it was and puts the
averaged weights into the checkpoints."""

from __future__ import annotations

import logging
import math
from types import SimpleNamespace

import pytest
import torch
from hydra.utils import instantiate
from lightning.pytorch.callbacks import EMAWeightAveraging

from nrio.cli.train import build, run
from nrio.data.synthetic import write_tiny_dataset
from nrio.training.callbacks import DivergenceStop, weight_ema
from nrio.training.checkpoint_io import load_checkpoint
from tests.training.test_train_cli import _compose, _tiny


def _trainer(value, epoch=0):
    strategy = SimpleNamespace(reduce_boolean_decision=lambda d, all=True: d)
    return SimpleNamespace(
        sanity_checking=False,
        callback_metrics={"val/ape_xy_rmse": torch.tensor(value)},
        current_epoch=epoch,
        strategy=strategy,
        should_stop=False,
    )


def _feed(cb, values):
    """Epoch (1-based) after which the callback stopped the trainer, or None."""
    for epoch, v in enumerate(values):
        trainer = _trainer(v, epoch)
        cb.on_validation_end(trainer, None)
        if trainer.should_stop:
            return epoch + 1
    return None


def test_the_session_17_run_that_ran_away_stops_after_epoch_9():
    # val/ape_xyz_rmse of that run, epochs 1-12 (of 20)
    diverged = [1.16, 0.61, 2.39, 2.76, 3.36, 5.68, 80.61, 12.53, 14.22, 55.1, 45.19, 37.84]
    cb = DivergenceStop(factor=10.0, patience=3)
    assert _feed(cb, diverged) == 9
    assert cb.stopped_epoch == 9 and cb.best == pytest.approx(0.61)


def test_a_wobbling_run_does_not_stop():
    healthy = [0.55, 0.24, 0.21, 0.32, 0.2, 0.94, 0.75, 0.31, 0.2, 0.16]  # up to 4.6 x its best
    cb = DivergenceStop(factor=10.0, patience=3)
    assert _feed(cb, healthy) is None and cb.stopped_epoch is None
    # a bad stretch shorter than the patience resets
    cb = DivergenceStop(factor=2.0, patience=3)
    assert _feed(cb, [1.0, 3.0, 3.0, 1.5, 3.0, 3.0, 1.0]) is None


def test_non_finite_values_count_as_diverged_and_never_become_the_best():
    cb = DivergenceStop(factor=10.0, patience=2)
    assert _feed(cb, [1.0, math.nan, math.inf]) == 3
    assert cb.best == 1.0


def test_its_state_survives_a_resume():
    cb = DivergenceStop(factor=10.0, patience=3)
    _feed(cb, [0.5, 6.0, 7.0])
    again = DivergenceStop(factor=10.0, patience=3)
    again.load_state_dict(cb.state_dict())
    assert _feed(again, [8.0]) == 1  # the third bad validation in a row


@pytest.mark.parametrize(
    ("kw", "match"),
    [({"factor": 0.5}, "factor must be a number >= 1"), ({"patience": 0}, "patience must be")],
)
def test_bad_settings_are_named(kw, match):
    with pytest.raises(ValueError, match=match):
        DivergenceStop(**kw)


def test_the_default_callbacks_watch_the_checkpoints_metric():
    cfg = _compose(["experiment=tunnel"])
    cb = instantiate(cfg.callbacks.divergence)
    assert isinstance(cb, DivergenceStop)
    assert cb.monitor == cfg.callbacks.checkpoint.monitor == "val/ape_xyz_rmse"


def test_nrio_train_stops_says_so_and_evaluates_the_best_checkpoint(tmp_path, monkeypatch, caplog):
    root = tmp_path / "tiny"
    write_tiny_dataset(root)
    monkeypatch.setattr(DivergenceStop, "_diverged", lambda self, value: True)
    cfg = _compose(
        _tiny(root, "model=ug", "trainer.max_epochs=3", "callbacks.divergence.patience=1")
    )
    with caplog.at_level(logging.WARNING, logger="nrio.train"):
        metrics = run(cfg, tmp_path / "run")
    assert metrics["ug/train/diverged_epoch"] == 1.0
    assert "training diverged: val/ape_xy_rmse" in caplog.text
    assert "ug/test/ape_xy_rmse" in metrics  # the figures are still there
    assert (tmp_path / "run" / "checkpoints" / "best.ckpt").is_file()


def test_the_epoch_summary_shows_that_epochs_own_validation(tmp_path, caplog):
    # it ran before the epoch's metrics were reduced, and showed the previous one's (until s17)
    root = tmp_path / "tiny"
    write_tiny_dataset(root)
    cfg = _compose(_tiny(root))
    with caplog.at_level(logging.INFO, logger="nrio.train"):
        run(cfg, tmp_path / "run")
    line = next(r.getMessage() for r in caplog.records if r.getMessage().startswith("epoch 1/1"))
    assert "train/loss_epoch=" in line  # the first epoch's own training loss
    shown = float(line.split("val/ape_xy_rmse=")[1].split()[0])
    ckpt = torch.load(tmp_path / "run" / "checkpoints" / "best.ckpt", weights_only=False)
    (state,) = [
        v
        for k, v in ckpt["callbacks"].items()
        if k.startswith("ModelCheckpoint") and v.get("best_model_score") is not None
    ]
    assert shown == pytest.approx(float(state["best_model_score"]), abs=1e-4)


def test_the_weight_ema_is_off_by_default(tmp_path):
    tiny_root = tmp_path / "tiny"
    write_tiny_dataset(tiny_root)
    for extra, on in (([], False), (["callbacks.ema.decay=0.9"], True)):
        cfg = _compose(_tiny(tiny_root, *extra))
        cfg.paths.run_dir = str(tmp_path / "run")
        _, _, trainer = build(cfg)
        assert any(isinstance(c, EMAWeightAveraging) for c in trainer.callbacks) == on


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"decay": 1.0}, "decay must be a number in"),
        ({"decay": 0.9, "start_step": -1}, "start_step"),
    ],
)
def test_bad_ema_settings_are_named(kw, match):
    with pytest.raises(ValueError, match=f"callbacks.ema: {match}"):
        weight_ema(**kw)


def test_the_ema_changes_what_is_checkpointed_not_the_training(tmp_path):
    root = tmp_path / "tiny"
    write_tiny_dataset(root)
    ckpts = {}
    for name, extra in (("off", []), ("ema", ["callbacks.ema.decay=0.5"])):
        run(_compose(_tiny(root, "model=ug", "trainer.max_epochs=3", *extra)), tmp_path / name)
        ckpts[name] = load_checkpoint(tmp_path / name / "checkpoints" / "last.ckpt")
    off, ema = ckpts["off"], ckpts["ema"]
    assert "current_model_state" not in off
    raw, averaged = ema["current_model_state"], ema["state_dict"]
    assert raw.keys() == off["state_dict"].keys()
    # the same training (the average is only read) ...
    for k, v in off["state_dict"].items():
        torch.testing.assert_close(raw[k], v, msg=k)
    # ... but the checkpoint (validated, evaluated, predicted from) holds the average
    assert int(ema["averaging_state"]["n_averaged"]) == ema["global_step"] >= 2
    assert averaged.keys() == raw.keys()
    assert any(not torch.equal(averaged[k], raw[k]) for k in raw if raw[k].is_floating_point())
