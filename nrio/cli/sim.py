"""``nrio-sim scene=indoor|outdoor|tunnel seed=0 out=DIR``: write a simulated dataset.

DIR receives one directory per sequence (``train_000``, ..., ``val_000``, ..., ``test_000``, ...)
in the generic format plus the simulator's labels, and ``splits.yaml``, ``scene.yaml`` and
``scene.png`` (see docs/simulator.md).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from nrio.cli._hydra import hydra_entry
from nrio.sim.generate import write_dataset

log = logging.getLogger("nrio.sim")


def run(cfg: DictConfig) -> Path:
    """The body of ``nrio-sim`` (also called by tests without Hydra's main)."""
    scene = OmegaConf.to_container(cfg.scene, resolve=True)
    t0 = time.perf_counter()
    out = write_dataset(
        scene,
        Path(cfg.out),
        seed=int(cfg.seed),
        plot=bool(cfg.plot),
        compress=bool(cfg.compress),
        overwrite=bool(cfg.overwrite),
    )
    log.info(
        "scene %s (seed %d) in %s after %.1f s",
        scene["name"],
        int(cfg.seed),
        out,
        time.perf_counter() - t0,
    )
    return out


main = hydra_entry("sim", lambda cfg, _run_dir: run(cfg), (FileExistsError, ValueError, KeyError))


if __name__ == "__main__":
    main()
