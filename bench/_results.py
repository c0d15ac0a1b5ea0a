"""Shared helpers of the bench/ commands: machine info, a section per benchmark in results.md,
and the full-load ranging pattern (every tag ranging its nearest anchors)."""

from __future__ import annotations

import dataclasses
import os
import platform
import re
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results.md"


def lsq_core_mode() -> str:
    """How `nrio.lsq.core` runs here: compiled by numba, or interpreted (NUMBA_DISABLE_JIT)."""
    import numba

    return "interpreted (NUMBA_DISABLE_JIT)" if numba.config.DISABLE_JIT else "numba"


def machine() -> str:
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} cores; Python {platform.python_version()}, torch "
        f"{torch.__version__}, {torch.get_num_threads()} torch thread(s); "
        f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC"
    )


def update_section(name: str, body: str) -> Path:
    """Replace (or append) the section ``## name`` of bench/results.md."""
    text = (
        RESULTS.read_text()
        if RESULTS.exists()
        else "# Benchmark results\n\nWritten by the commands in bench/; rerun them to refresh.\n"
    )
    section = f"## {name}\n\n{body.strip()}\n"
    pattern = re.compile(rf"^## {re.escape(name)}\n.*?(?=^## |\Z)", re.S | re.M)
    text = (
        pattern.sub(section + "\n", text)
        if pattern.search(text)
        else text.rstrip() + "\n\n" + section
    )
    RESULTS.write_text(text.rstrip() + "\n")
    return RESULTS


def nearest_anchors(seq, n_anchors: int = 9, sigma: float = 0.05, seed: int = 0):
    """``seq`` with every tag ranging the ``n_anchors`` anchors nearest to the body."""
    rng = np.random.default_rng(seed)
    from nrio.geometry.poses import tag_positions_w

    gt = seq.gt_at_steps()
    q = tag_positions_w(gt, seq.tags_b)
    d = np.linalg.norm(q[:, :, None] - seq.anchors_w[None, None], axis=-1)
    near = np.argsort(np.linalg.norm(gt[:, None, :3] - seq.anchors_w[None], axis=-1), axis=1)
    mask = np.zeros(d.shape, dtype=bool)
    np.put_along_axis(mask, near[:, None, :n_anchors].repeat(seq.num_tags, 1), True, axis=2)
    ranges = d + 0.1 + sigma * rng.standard_normal(d.shape)
    return dataclasses.replace(seq, ranges=np.where(mask, ranges, 0.0), mask=mask)
