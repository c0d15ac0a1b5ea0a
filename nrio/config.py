"""Hydra/OmegaConf glue: where the configs live and the custom resolvers they use.

Resolvers:
- ``${nrio.resource:datasets/planar_uwb_cuhksz}``: a path inside the installed package's
  ``nrio/resources`` (the embedded datasets).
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


def register_resolvers() -> None:
    if not OmegaConf.has_resolver("nrio.resource"):
        OmegaConf.register_new_resolver("nrio.resource", resource)


def config_dir() -> str:
    if not (CONFIG_DIR / "eval.yaml").is_file():
        raise FileNotFoundError(
            f"nrio's Hydra configs were not found in {CONFIG_DIR}; install nrio from its "
            "source tree with `pip install -e .`"
        )
    return str(CONFIG_DIR)


register_resolvers()
