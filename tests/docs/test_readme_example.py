"""The README's Python example runs as printed and streams sensible poses."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[2] / "README.md"


def test_the_readme_localizer_example_runs_and_follows_the_track():
    (code,) = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    ns: dict = {}
    exec(compile(code, str(README), "exec"), ns)
    seq, loc, pose = ns["seq"], ns["loc"], ns["pose"]
    assert loc.valid and pose.shape == (7,) and np.isfinite(pose).all()
    gt = seq.gt_at_steps()[199]
    assert np.linalg.norm(pose[:2] - gt[:2]) < 0.1  # metres: the pretrained UG on its test track
