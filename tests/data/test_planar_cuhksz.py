"""The CUHK-SZ importer (on files in the original layout) and the embedded indoor copy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from nrio.baselines.uls import ULS, ULSCalib
from nrio.cli.import_ import main as import_main
from nrio.config import resource
from nrio.data.folder import read_sequence, read_split
from nrio.data.importers import planar_cuhksz as pc
from nrio.evaluation.runner import evaluate_method

SHARED = Path(__file__).resolve().parents[3] / "shared" / "datasets" / "planar_uwb_cuhksz"


def _write_original(src: Path, track: str, n: int = 20) -> None:
    aligned = src / "aligned"
    aligned.mkdir(parents=True, exist_ok=True)
    day = 738748.4 + np.arange(n) * 0.01 / 86400
    cols = [f"t{i}_a{j}" for i in range(3) for j in range(8)]
    uwb = pd.DataFrame(np.full((n, 24), 3.0) + np.arange(24) * 0.01, columns=cols)
    uwb.insert(0, "datenum", day)
    uwb.to_csv(aligned / f"UWB_dynamic_exp_{track}.csv", index=False)
    pd.DataFrame({"datenum": day, "x": np.linspace(0, 1, n), "y": 0.5, "yaw_deg": 90.0}).to_csv(
        aligned / f"motion_capture_dynamic_exp_{track}.csv", index=False
    )


def test_importer_on_original_layout(tmp_path):
    src = tmp_path / "src"
    for tr in pc.TRACKS:
        _write_original(src, tr)
    (src / "LICENSE").write_text("MIT License\n")
    assert import_main(["planar-cuhksz", str(src), str(tmp_path / "dst")]) == 0
    seq = read_sequence(tmp_path / "dst" / "mid")
    assert (seq.num_steps, seq.num_tags, seq.num_anchors) == (20, 3, 8)
    np.testing.assert_allclose(seq.t[1], 0.01, atol=1e-5)
    # tag-major columns: t1_a2 is column 1*8+2
    np.testing.assert_allclose(seq.ranges[0, 1, 2], 3.0 + 0.10)
    assert seq.meta.planar and seq.meta.height == pc.BODY_HEIGHT
    np.testing.assert_allclose(seq.gt[0, 3:], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    assert (tmp_path / "dst" / "LICENSE").read_text().startswith("MIT")


def test_importer_reports_missing_files(tmp_path, capsys):
    assert import_main(["planar-cuhksz", str(tmp_path), str(tmp_path / "dst")]) == 2
    assert "UWB_dynamic_exp_fast.csv" in capsys.readouterr().err


def test_embedded_copy_is_complete_and_attributed():
    root = Path(resource("datasets/planar_uwb_cuhksz"))
    assert "MIT License" in (root / "LICENSE").read_text()
    assert "Jiang" in (root / "README.md").read_text()
    sizes = {tr: read_sequence(root / tr).num_steps for tr in pc.TRACKS}
    assert sizes == {"fast": 13471, "mid": 12906, "slow": 31101}


@pytest.mark.skipif(not SHARED.is_dir(), reason="the original dataset is not beside this checkout")
def test_embedded_copy_matches_original_files():
    seq = read_sequence(Path(resource("datasets/planar_uwb_cuhksz")) / "mid")
    orig = pc.load_track(SHARED, "mid")
    np.testing.assert_array_equal(seq.ranges, orig.ranges)
    np.testing.assert_array_equal(seq.gt, orig.gt)


def test_indoor_uls_figures_reproduce_the_paper():
    """The README's table: squared 0.17-0.25 m (paper 0.21), range ~0.15 m, calib ~0.04 m."""
    root = resource("datasets/planar_uwb_cuhksz")
    test = {"test": read_split(root, ["mid"])}
    sq, _ = evaluate_method(ULS(residual="squared"), test, warmup=False)
    rg, _ = evaluate_method(ULS(residual="range"), test, warmup=False)
    calib = ULSCalib(residual="range", bias_estimator="mean").fit(
        read_split(root, ["fast[0:0.85]", "slow[0:0.85]"])
    )
    cal, _ = evaluate_method(calib, test, warmup=False)
    assert 0.17 <= sq["uls/test/ape_xy_rmse"] <= 0.25
    assert 0.12 <= rg["uls/test/ape_xy_rmse"] <= 0.18
    assert cal["uls_calib/test/ape_xy_rmse"] <= 0.05
