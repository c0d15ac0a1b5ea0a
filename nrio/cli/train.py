"""``nrio-train [experiment=...] [model=...]``: train a variant, evaluate it online, compare.

At the end of a run the run directory holds ``metrics.json`` (keys ``<method>/<split>/<metric>``
for the model and the baselines), TUM trajectories, the best and last checkpoints, TensorBoard
events and the resolved config.
"""

from __future__ import annotations

import logging
import os
import subprocess
import time
from pathlib import Path

import lightning as L
import torch
from hydra.utils import instantiate
from lightning.pytorch.callbacks import LearningRateMonitor, ProgressBar
from omegaconf import DictConfig, OmegaConf, open_dict

from nrio.cli._hydra import hydra_entry
from nrio.config_schema import ConfigError, checked_rotation_correction, validate_config
from nrio.data.errors import DataFormatError
from nrio.evaluation.report import print_table
from nrio.evaluation.runner import evaluate_method, write_json
from nrio.training.augment import AUGMENTATIONS
from nrio.training.callbacks import DivergenceStop
from nrio.training.checkpoint_io import (
    AtomicCheckpointIO,
    CorruptCheckpointError,
    load_checkpoint,
    newest_valid_checkpoint,
)
from nrio.training.module import NRIOModule, check_compile_backend
from nrio.training.online import ModelMethod
from nrio.training.prepare import height_prior

log = logging.getLogger("nrio.train")


def _git_commit() -> str:
    try:
        return (
            subprocess.run(
                ["git", "rev-parse", "HEAD"],
                capture_output=True,
                text=True,
                timeout=5,
                cwd=Path(__file__).resolve().parent,
            ).stdout.strip()
            or "unknown"
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _check_writable(run_dir: Path) -> None:
    """Fail at start, not after hours of training, if outputs cannot be written."""
    run_dir.mkdir(parents=True, exist_ok=True)
    probe = run_dir / ".write_test"
    try:
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise OSError(f"run directory {run_dir} is not writable: {e}") from e


def build(cfg: DictConfig):
    """Instantiate datamodule, LightningModule and Trainer from a composed config."""
    from datamodules import WindowDataModule

    dm = WindowDataModule(
        data=OmegaConf.to_container(cfg.data, resolve=True),
        uls=OmegaConf.to_container(cfg.prior_uls, resolve=True),
        seed=cfg.seed,
        range_bias=cfg.get("range_bias"),
        **cfg.windows,
    )
    model = instantiate(cfg.model)
    scheduler = (
        instantiate(cfg.scheduler) if cfg.get("scheduler") and "_target_" in cfg.scheduler else None
    )
    augment = [cls(**cfg.augment[k]) for k, cls in AUGMENTATIONS.items() if cfg.augment.get(k)]
    module = NRIOModule(
        model,
        instantiate(cfg.loss),
        instantiate(cfg.optimizer),
        scheduler,
        augment,
        config={
            "model": OmegaConf.to_container(cfg.model, resolve=True),
            "prior_uls": OmegaConf.to_container(cfg.prior_uls, resolve=True),
        },
        **cfg.module,
    )
    logger = instantiate(cfg.logger) if cfg.get("logger") and "_target_" in cfg.logger else False
    callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values() if "_target_" in c]
    callbacks = [c for c in callbacks if c is not None]  # a factory's "off" (callbacks.ema)
    if not cfg.trainer.get("enable_progress_bar", True):
        callbacks = [c for c in callbacks if not isinstance(c, ProgressBar)]
    if not logger:  # logger=none: nothing to monitor the learning rate into
        callbacks = [c for c in callbacks if not isinstance(c, LearningRateMonitor)]
    trainer = instantiate(
        cfg.trainer,
        logger=logger,
        callbacks=callbacks,
        default_root_dir=cfg.paths.run_dir,
        plugins=[AtomicCheckpointIO()],  # temp file + os.replace, the previous one kept
    )
    return dm, module, trainer


def run(cfg: DictConfig, run_dir: Path) -> dict[str, float]:
    """The body of ``nrio-train`` (tests call it without Hydra's main)."""
    t_start = time.perf_counter()
    validate_config(cfg)  # wrong types or values fail here, with the key named
    run_dir = Path(run_dir)
    _check_writable(run_dir)
    with open_dict(cfg):
        cfg.paths.run_dir = str(run_dir)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    L.seed_everything(cfg.seed, workers=True)
    (run_dir / "config.yaml").write_text(
        f"# git commit: {_git_commit()}\n" + OmegaConf.to_yaml(cfg, resolve=True)
    )
    log.info("resolved config:\n%s", OmegaConf.to_yaml(cfg, resolve=True))

    dm, module, trainer = build(cfg)
    if module.compile:  # fails here rather than at the first batch (no compiler, no backend)
        try:
            check_compile_backend(module.compile_backend)
        except ValueError as e:
            raise ConfigError("module.compile_backend", str(e)) from None
    eval_rotation = checked_rotation_correction(  # a bad value fails before training
        module.model, cfg.evaluate.get("rotation_correction"), "evaluate.rotation_correction"
    )
    dm.setup()
    # the fitted pair biases (and anchor offsets) travel with the checkpoints (nrio-predict,
    # Localizer)
    module.config["range_bias"] = dm.range_bias.to_records() if dm.range_bias else None
    if cfg.data.get("resample_hz") is not None:  # the step assembly travels with the model too
        module.config["steps"] = {
            "resample_hz": float(cfg.data.resample_hz),
            "resample_max_age_s": float(cfg.data.resample_max_age_s),
        }
    for anchor, offset in sorted(dm.range_bias.anchor_offset.items() if dm.range_bias else []):
        log.info("range_bias: anchor %s moved by %s m from its survey", anchor, offset.round(4))
    if module.model.start_height_prior:  # the train flights' heights, in the state dict
        try:
            mean, std = height_prior(dm.sequences["train"])
        except ValueError as e:
            raise ConfigError("model.start_height_prior", str(e)) from None
        module.model.set_start_height(mean, std)
        log.info("start height prior from the train flights: %.3f +- %.3f m", mean, std)
    ckpt_path = cfg.ckpt_path
    if ckpt_path == "last":  # the newest checkpoint that loads (a corrupt one is skipped)
        found = newest_valid_checkpoint(run_dir / "checkpoints")
        ckpt_path = str(found) if found else None
        log.info("resuming from %s", ckpt_path or "scratch (no valid checkpoint)")
    trainer.fit(module, datamodule=dm, ckpt_path=ckpt_path)
    if not trainer.is_global_zero:  # DDP: rank 0 alone evaluates and writes the outputs
        return {}

    best = (
        getattr(trainer.checkpoint_callback, "best_model_path", "")
        if trainer.checkpoint_callback
        else ""
    )
    if best and os.path.isfile(best):
        state = load_checkpoint(best)["state_dict"]
        module.load_state_dict(state)
        log.info("evaluating the best checkpoint %s", best)
    splits = {s: dm.sequences[s] for s in cfg.evaluate.splits if dm.sequences.get(s)}
    name = module.model.name
    if eval_rotation is not None:
        module.model.rotation_correction = eval_rotation
        log.info("online passes with rotation_correction=%s", eval_rotation)
    metrics, _ = evaluate_method(
        ModelMethod(
            module.model,
            OmegaConf.to_container(cfg.prior_uls, resolve=True),
            range_bias=dm.range_bias,
        ),
        splits,
        out_dir=run_dir,
        warmup=False,
        data_root=cfg.data.get("root"),
    )
    metrics[f"{name}/train/wall_s"] = time.perf_counter() - t_start
    for cb in trainer.callbacks:  # a diverged run says so next to its figures
        if isinstance(cb, DivergenceStop) and cb.stopped_epoch is not None:
            metrics[f"{name}/train/diverged_epoch"] = float(cb.stopped_epoch)
    write_json(run_dir / "metrics.json", metrics)  # the model's figures are safe from here on
    methods, failed = [name], []
    for key, bcfg in (cfg.get("baselines") or {}).items():
        if bcfg is None:  # switched off by the experiment (``baselines.<key>: null``)
            continue
        try:
            method = instantiate(bcfg)
            if method.needs_training:
                method.fit(dm.sequences["train"])
            m, _ = evaluate_method(method, splits, out_dir=run_dir, data_root=cfg.data.get("root"))
        except Exception:  # a broken baseline must not cost the trained model's results
            log.exception("baseline %s failed; its rows are missing from the table", key)
            failed.append(key)
            continue
        metrics.update(m)
        methods.append(method.name)
        write_json(run_dir / "metrics.json", metrics)
    print_table(metrics, methods, list(splits))
    if trainer.logger and hasattr(trainer.logger, "log_hyperparams"):
        hp = {
            "model": name,
            "seed": cfg.seed,
            **{k: v for k, v in OmegaConf.to_container(cfg.windows).items()},
        }
        # variant-neutral tags (the model is an hparam), so that the hparams tab of a sweep
        # lines up every variant's final figures in the same columns
        final = {
            f"final/{k[len(name) + 1 :]}": v
            for k, v in metrics.items()
            if k.startswith(f"{name}/") and k.count("/") == 2
        }
        trainer.logger.log_hyperparams(hp, final)
    test_key = f"{name}/test/ape_xy_rmse"
    total = time.perf_counter() - t_start
    metrics[f"{name}/train/total_s"] = total  # the whole run, the baselines' passes included
    write_json(run_dir / "metrics.json", metrics)
    log.info(
        "done in %.0f s (training and the model's passes %.0f s): %s = %s; outputs in %s",
        total,
        metrics[f"{name}/train/wall_s"],
        test_key,
        f"{metrics[test_key]:.4f} m" if test_key in metrics else "n/a",
        run_dir,
    )
    if failed:
        raise RuntimeError(
            f"baseline(s) {failed} failed (see the log); the model's metrics are in {run_dir}"
        )
    return metrics


main = hydra_entry("train", run, (DataFormatError, ConfigError, CorruptCheckpointError))


if __name__ == "__main__":
    main()
