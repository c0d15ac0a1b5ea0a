"""The reference docs name what exists: every repository path and every config option they
mention (README.md, docs/*.md, bench/README.md; the research log under docs/results/ is a
record and is not checked)."""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf

from nrio.config import config_dir

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", ROOT / "bench" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
# a repository path: starts with one of the top-level folders, ends in a file or a folder
PATH = re.compile(r"(?<![\w./-])((?:nrio|conf|docs|bench|tests|datamodules)/[\w./-]*[\w/])")
# a config option in backticks: `group.key` or `group.key=value`
OPTION = re.compile(
    r"`((?:model|module|data|loss|windows|augment|callbacks|trainer|ir|evaluate|prior_uls|"
    r"baselines)(?:\.[A-Za-z0-9_]+)+)(?:=[^`]*)?`"
)
# misspelt keys that docs/robustness.md shows being refused
REFUSED_EXAMPLES = {"module.lr", "windows.windw"}


def _mentions(pattern: re.Pattern) -> list[tuple[str, str]]:
    out = []
    for doc in DOCS:
        for m in pattern.finditer(doc.read_text()):
            out.append((doc.relative_to(ROOT).as_posix(), m.group(1)))
    return sorted(set(out))


@cache
def _keys() -> set[str]:
    """Every dotted key of the training config composed for each experiment and variant."""
    keys: set[str] = set()

    def walk(node, prefix: str) -> None:
        if isinstance(node, DictConfig):
            for k in node.keys():
                path = f"{prefix}.{k}" if prefix else str(k)
                keys.add(path)
                walk(node._get_node(k), path)

    conf = Path(config_dir())
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        for exp in sorted(p.stem for p in (conf / "experiment").glob("*.yaml")):
            for model in ("ug", "ulsg", "ir_ug", "ir_ulsg"):
                cfg = compose("train", overrides=[f"experiment={exp}", f"model={model}"])
                walk(OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"]), "")
    return keys


# a pattern such as docs/results/<scene>/ names no one path
PATHS = [(doc, p) for doc, p in _mentions(PATH) if "<" not in p and "*" not in p]
OPTIONS = [(doc, o) for doc, o in _mentions(OPTION) if o not in REFUSED_EXAMPLES]


@pytest.mark.parametrize("doc, path", PATHS)
def test_every_path_the_docs_name_exists(doc, path):
    target = path.rstrip("/.")
    assert (ROOT / target).exists(), f"{doc} names {path}, which does not exist"


@pytest.mark.parametrize("doc, option", OPTIONS)
def test_every_option_the_docs_name_is_a_config_key(doc, option):
    keys = _keys()
    # a key under a mapping that takes any entry (trainer.*: lightning.Trainer's arguments)
    free = ("trainer.", "baselines.", "callbacks.")
    assert option in keys or option.startswith(free) and option.split(".")[0] in keys, (
        f"{doc} names `{option}`, which no composed training config has"
    )
