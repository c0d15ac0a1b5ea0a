"""``nrio-eval method=uls|uls_calib data=...``: evaluate a classical method on a dataset.

Writes ``metrics.json`` (flat keys ``<method>/<split>/<metric>``) and TUM trajectories into
the Hydra run directory and prints a table.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from nrio.cli._hydra import hydra_entry
from nrio.data.errors import DataFormatError
from nrio.data.splits import load_splits
from nrio.evaluation.report import print_table
from nrio.evaluation.runner import evaluate_method, write_json

log = logging.getLogger("nrio.eval")


def run(cfg: DictConfig, out_dir: Path) -> dict[str, float]:
    """The body of ``nrio-eval`` (also called by tests without Hydra's main)."""
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    splits = list(cfg.splits)
    unknown = [s for s in splits if s not in ("train", "val", "test")]
    if unknown:
        raise ValueError(f"config key 'splits': unknown split(s) {unknown}")
    method = instantiate(cfg.method)
    need = tuple(dict.fromkeys((["train"] if method.needs_training else []) + splits))
    data = load_splits(cfg.data, need)
    if method.needs_training:
        if not data["train"]:
            raise ValueError(f"method {method.name!r} needs training data: data.train is empty")
        method.fit(data["train"])
    metrics, _ = evaluate_method(
        method, {s: data[s] for s in splits}, out_dir=out_dir, data_root=cfg.data.get("root")
    )
    write_json(out_dir / "metrics.json", metrics)
    (out_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    print_table(metrics, [method.name], splits)
    log.info("metrics written to %s", out_dir / "metrics.json")
    return metrics


main = hydra_entry("eval", run, (DataFormatError,))


if __name__ == "__main__":
    main()
