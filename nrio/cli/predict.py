"""``nrio-predict ckpt=PATH data.root=DIR data.test=[...]``: a trained model on new sequences.

Runs the checkpoint's model online over every sequence (the test protocol: start from ULS, each
estimate is the next prior) and writes TUM trajectories into the run directory, plus
``metrics.json`` for the sequences that have ground truth. The model is rebuilt from the
config saved inside the checkpoint; no training config is needed.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from nrio.cli._hydra import hydra_entry
from nrio.config_schema import checked_rotation_correction
from nrio.data.errors import DataFormatError
from nrio.data.splits import load_splits
from nrio.evaluation.compare import trained_run
from nrio.evaluation.report import print_table
from nrio.evaluation.runner import evaluate_method, write_json
from nrio.localizer import checkpoint_path, load_model
from nrio.training.online import ModelMethod

log = logging.getLogger("nrio.predict")


def run(cfg: DictConfig, out_dir: Path) -> dict[str, float]:
    """The body of ``nrio-predict`` (tests call it without Hydra's main)."""
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    model, info = load_model(cfg.ckpt)
    rotation = checked_rotation_correction(
        model, cfg.get("rotation_correction"), "rotation_correction"
    )
    if rotation is not None:
        model.rotation_correction = rotation
    splits = [s for s in cfg.splits if cfg.data.get(s)]
    if not splits:
        raise ValueError(f"nothing to predict: data.{'/'.join(cfg.splits)} is empty")
    steps = info.get("steps") or {}
    if cfg.data.get("resample_hz") is None and steps.get("resample_hz") is not None:
        with open_dict(cfg):  # assemble steps as the model was trained to read them
            cfg.data.resample_hz = steps["resample_hz"]
            cfg.data.resample_max_age_s = steps["resample_max_age_s"]
        log.info(
            "data.resample_hz=%g, data.resample_max_age_s=%g: the checkpoint's step assembly",
            cfg.data.resample_hz,
            cfg.data.resample_max_age_s,
        )
    data = load_splits(cfg.data, tuple(splits))
    method = ModelMethod.from_checkpoint_info(model, info)
    metrics, trajectories = evaluate_method(
        method, data, out_dir=out_dir, warmup=False, data_root=cfg.data.get("root")
    )
    write_json(out_dir / "metrics.json", metrics)
    record = OmegaConf.to_container(cfg, resolve=True)
    record["trained"] = trained_run(checkpoint_path(cfg.ckpt), model.name)  # for nrio-compare
    (out_dir / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(record)))
    n = sum(len(v) for v in trajectories.values())
    with_gt = sum(s.has_gt for seqs in data.values() for s in seqs)
    if with_gt:
        print_table(metrics, [model.name], splits)
    log.info(
        "%s: %d sequence(s) estimated (%d with ground truth); trajectories in %s",
        model.name,
        n,
        with_gt,
        out_dir / "trajectories",
    )
    return metrics


main = hydra_entry("predict", run, (DataFormatError, FileNotFoundError, ValueError))


if __name__ == "__main__":
    main()
