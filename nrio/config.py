"""Hydra/OmegaConf glue: where the configs live and the custom resolvers they use.

Resolvers:
- ``${nrio.resource:datasets/planar_uwb_cuhksz}``: a path inside the installed package's
  ``nrio/resources`` (the embedded datasets).
- ``${nrio.sim:tunnel,0}``: the root of a simulated dataset (scene, seed), generated and cached on
  first use (`nrio.sim.generate.ensure_dataset`).
- ``${nrio.sim_split:tunnel,train}``: the sequence names of a simulated split.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import OmegaConf

PACKAGE_DIR = Path(__file__).resolve().parent
RESOURCES = PACKAGE_DIR / "resources"
CONFIG_DIR = PACKAGE_DIR.parent / "conf"


def resource(rel: str) -> str:
    path = RESOURCES / rel
    if not path.exists():
        raise FileNotFoundError(f"no embedded resource {rel!r} (looked in {RESOURCES})")
    return str(path)


def sim_dataset(scene: str, seed: int = 0) -> str:
    from nrio.sim.generate import ensure_dataset  # lazy: nrio.sim imports this module

    return str(ensure_dataset(scene, seed=int(seed)))


def sim_split(scene: str, split: str) -> list[str]:
    from nrio.sim.generate import split_names

    return split_names(scene, split)


def register_resolvers() -> None:
    for name, fn in (
        ("nrio.resource", resource),
        ("nrio.sim", sim_dataset),
        ("nrio.sim_split", sim_split),
    ):
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn)


def config_dir() -> str:
    if not (CONFIG_DIR / "eval.yaml").is_file():
        raise FileNotFoundError(
            f"nrio's Hydra configs were not found in {CONFIG_DIR}; install nrio from its "
            "source tree with `pip install -e .`"
        )
    return str(CONFIG_DIR)


register_resolvers()
