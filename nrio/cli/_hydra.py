"""The one Hydra entry point shared by the CLIs: config lookup, run directory, clean errors."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from nrio.config import config_dir

log = logging.getLogger("nrio")


def hydra_entry(
    config_name: str,
    run: Callable[[DictConfig, Path], object],
    user_errors: tuple[type[BaseException], ...],
) -> Callable[[], None]:
    """A console-script ``main`` running ``run(cfg, run_dir)`` under Hydra.

    Errors of the kinds in ``user_errors`` (bad data, bad arguments) are logged as one line and
    exit with status 2 instead of a traceback.
    """

    @hydra.main(version_base="1.3", config_path=config_dir(), config_name=config_name)
    def _main(cfg: DictConfig):
        try:
            result = run(cfg, Path(HydraConfig.get().runtime.output_dir))
            # a sweeper (Optuna) minimises the run's ``optimized_metric``, a float
            key = cfg.get("optimized_metric")
            return result.get(key, float("nan")) if key and isinstance(result, dict) else result
        except user_errors as e:
            log.error("%s: %s", type(e).__name__, e)
            sys.exit(2)

    def main() -> None:
        _main()

    return main
