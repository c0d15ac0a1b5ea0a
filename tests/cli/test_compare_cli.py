"""nrio-compare on a fake multirun directory: numbers, failed runs, tables and plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from nrio.cli.compare import main
from nrio.evaluation.compare import compare, find_runs, read_run
from nrio.evaluation.conditions import errors_frame, write_errors_csv
from nrio.evaluation.tum import write_tum

# (model, seed) -> test xy, xyz RMSE of the model
RESULTS = {
    ("ug", 0): (0.10, 0.20),
    ("ug", 1): (0.14, 0.26),
    ("ulsg", 0): (0.05, 0.11),
    ("ulsg", 1): (0.07, 0.13),
}
ULS = (0.30, 0.50)  # deterministic: the same in every run
T = 50


def _poses(offset: float) -> np.ndarray:
    t = np.arange(T) * 0.1
    p = np.zeros((T, 7))
    p[:, 0], p[:, 1], p[:, 6] = np.cos(t) * 3 + offset, np.sin(t) * 2, 1.0
    return p


def _write_method(run: Path, method: str, xy: float, xyz: float, metrics: dict) -> None:
    for k, v in {"ape_xy_rmse": xy, "ape_xyz_rmse": xyz, "num_frames": T}.items():
        metrics[f"{method}/test/{k}"] = v
        metrics[f"{method}/test/s1/{k}"] = v
    for cond, f in (("inside_hull", 0.5), ("outside_hull", 2.0), ("normal", 0.8), ("missing", 3)):
        metrics[f"{method}/test/cond/{cond}/ape_xy_rmse"] = xy * f
        metrics[f"{method}/test/cond/{cond}/ape_xyz_rmse"] = xyz * f
    metrics[f"{method}/test/frames_per_s"] = 1000.0 + np.random.default_rng().random()
    base = run / "trajectories" / method / "test"
    t = np.arange(T) * 0.1
    write_tum(base / "s1.tum", t, _poses(xy))
    write_tum(base / "s1.gt.tum", t, _poses(0.0))
    k = np.arange(T)
    labels = pd.DataFrame(
        {
            "num_anchors": np.where((k > 20) & (k < 30), 1, 4),
            "inside_hull": k < 40,
            "missing_window": (k > 20) & (k < 30),
            "few_anchors": (k > 22) & (k < 26),
        }
    )
    err = np.full(T, xyz) + 0.01 * k
    errors = {"xy": err * 0.5, "xyz": err, "z": err * 0.1, "rot_deg": err}
    write_errors_csv(base / "s1.errors.csv", errors_frame(t, errors, np.ones(T, bool), labels))


def _write_run(root: Path, model: str, seed: int, status: str = "ok") -> Path:
    overrides = ["experiment=tunnel", f"model={model}", f"seed={seed}"]
    run = root / ",".join(overrides)
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    (run / ".hydra" / "hydra.yaml").write_text(
        yaml.safe_dump(
            {"hydra": {"runtime": {"choices": {"experiment": "tunnel", "model": model}}}}
        )
    )
    cfg = {"seed": seed, "model": {"name": model, "use_ls": model == "ulsg"}}
    (run / "config.yaml").write_text("# git commit: abc\n" + yaml.safe_dump(cfg))
    if status == "failed":
        (run / "train.log").write_text("Traceback ...\n")
        return run
    metrics: dict = {}
    if status == "ok":
        _write_method(run, model, *RESULTS[(model, seed)], metrics)
        metrics[f"{model}/train/wall_s"] = 12.0
    _write_method(run, "uls", *ULS, metrics)
    (run / "metrics.json").write_text(json.dumps(metrics))
    return run


@pytest.fixture
def multirun(tmp_path) -> Path:
    root = tmp_path / "multirun" / "train" / "2024-01-01_00-00-00"
    for model, seed in RESULTS:
        _write_run(root, model, seed)
    _write_run(root, "ulsg", 2, status="failed")
    _write_run(root, "ug", 2, status="missing")
    (root / "multirun.yaml").write_text("hydra: {}\n")
    return root


def test_find_and_read_runs(multirun):
    dirs = find_runs([multirun])
    assert len(dirs) == 6
    run = read_run(multirun / "experiment=tunnel,model=ug,seed=1")
    got = (run.scene, run.model, run.seed, run.variant, run.status)
    assert got == ("tunnel", "ug", 1, "ug", "ok")
    failed = read_run(multirun / "experiment=tunnel,model=ulsg,seed=2")
    assert failed.status == "failed" and "metrics.json" in failed.reason
    assert read_run(multirun / "experiment=tunnel,model=ug,seed=2").status == "missing"


def test_a_resumed_run_stays_in_its_variant(multirun):
    run_dir = multirun / "experiment=tunnel,model=ug,seed=1"
    overrides = yaml.safe_load((run_dir / ".hydra" / "overrides.yaml").read_text())
    resumed = [*overrides, "ckpt_path=/somewhere/last.ckpt"]
    (run_dir / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(resumed))
    assert read_run(run_dir).variant == "ug"
    (run_dir / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([*overrides, "threads=1"]))
    assert read_run(run_dir).variant == "ug"  # how many threads computed it: the same variant
    (run_dir / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([*overrides, "lr=1"]))
    assert read_run(run_dir).variant != "ug"  # other overrides still make a variant


def test_compare_numbers_failed_rows_and_plots(multirun, tmp_path):
    out = tmp_path / "out"
    rep = compare([multirun], out)
    wide = pd.read_csv(out / "compare.csv")
    row = lambda m: wide[wide["method"] == m].iloc[0]  # noqa: E731
    ug, ulsg, uls = row("ug"), row("ulsg"), row("uls")
    assert ug["test/ape_xy_rmse/mean"] == pytest.approx(0.12)
    assert ug["test/ape_xy_rmse/std"] == pytest.approx(np.std([0.10, 0.14], ddof=1))
    assert ug["test/ape_xy_rmse/n"] == 2
    assert ug["status"] == "2/3 ok"
    assert ulsg["test/ape_xyz_rmse/mean"] == pytest.approx(0.12)
    assert ulsg["test/cond/missing/ape_xy_rmse/mean"] == pytest.approx(0.18)
    # the deterministic baseline of 5 runs counts once
    assert uls["kind"] == "baseline"
    assert uls["test/ape_xy_rmse/mean"] == pytest.approx(0.30)
    assert uls["test/ape_xy_rmse/std"] == 0 and uls["test/ape_xy_rmse/n"] == 1
    assert uls["runs"] == 5
    # failed and missing runs are rows of their own
    failed = row("ulsg seed=2")
    assert failed["kind"] == "failed" and "metrics.json" in failed["reason"]
    assert row("ug seed=2")["kind"] == "missing"
    assert rep.conditions == ["inside_hull", "outside_hull", "normal", "missing"]

    md = (out / "compare.md").read_text()
    assert "| ug | model | 0.120 ± 0.028 | 0.230 ± 0.042 | 2 | 2/3 ok |" in md
    assert "Table IV" in md and "outside_hull xy" in md
    assert "| ulsg seed=2 | failed |" in md
    for png in ("ape_box.png", "trajectories.png", "error_over_time.png"):
        p = out / png
        assert p.is_file() and p.stat().st_size > 5000, png
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_run_that_diverged_in_training_is_marked_in_its_row_and_in_the_runs(multirun, tmp_path):
    run_dir = multirun / "experiment=tunnel,model=ug,seed=1"
    metrics = json.loads((run_dir / "metrics.json").read_text())
    metrics["ug/train/diverged_epoch"] = 9.0
    (run_dir / "metrics.json").write_text(json.dumps(metrics))
    run = read_run(run_dir)
    assert run.status == "ok" and run.reason.startswith("diverged in training")
    compare([multirun], tmp_path / "out")
    wide = pd.read_csv(tmp_path / "out" / "compare.csv")
    ug = wide[wide["method"] == "ug"].iloc[0]
    assert ug["status"] == "2/3 ok, 1 diverged"
    assert ug["test/ape_xy_rmse/n"] == 2  # its figures still count
    md = (tmp_path / "out" / "compare.md").read_text()
    assert "| ok: diverged in training, stopped after epoch 9 (callbacks.divergence) |" in md


def test_low_valid_rows_are_marked_and_a_missing_rotation_reads_n_a(multirun, tmp_path):
    run_dir = multirun / "experiment=tunnel,model=ug,seed=1"
    metrics = json.loads((run_dir / "metrics.json").read_text())
    metrics["ug/test/low_valid"] = 1
    metrics["uls/test/low_valid"] = 1
    (run_dir / "metrics.json").write_text(json.dumps(metrics))
    compare([multirun], tmp_path / "out", metrics=["ape_xy_rmse", "ape_rot_deg_rmse"])
    wide = pd.read_csv(tmp_path / "out" / "compare.csv")
    assert (
        wide[wide["method"] == "ug"]
        .iloc[0]["status"]
        .endswith("estimated < 50 % of frames in 1 run(s)")
    )
    assert wide[wide["method"] == "uls"].iloc[0]["status"] == "estimated < 50 % of frames"
    md = (tmp_path / "out" / "compare.md").read_text()
    assert "n/a" in md  # no run here scored a rotation


def test_the_report_names_the_sweep_relative_to_where_it_runs(multirun, tmp_path, monkeypatch):
    monkeypatch.chdir(multirun.parent)
    compare([multirun], tmp_path / "out", plots=False)
    first = (tmp_path / "out" / "compare.md").read_text().splitlines()[0]
    assert first == "# Comparison of 6 run(s) in 2024-01-01_00-00-00, split `test`"


def test_cli_writes_into_the_multirun_dir(multirun, capsys):
    assert main([str(multirun), "--no-plots", "--metrics", "ape_xy_rmse"]) == 0
    assert (multirun / "compare.md").is_file() and (multirun / "compare.csv").is_file()
    assert not (multirun / "ape_box.png").exists()
    out = capsys.readouterr().out
    assert "Table III" in out and "6 run(s), 2 failed or missing" in out
    # the outputs are not mistaken for a run the second time
    assert main([str(multirun), "--no-plots", "--quiet"]) == 0


def test_cli_errors(tmp_path, capsys):
    assert main([str(tmp_path / "nope")]) == 2
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty")]) == 2
    assert "no run directory" in capsys.readouterr().err


def test_several_run_dirs_and_eval_runs(tmp_path):
    """Single runs given one by one; an nrio-eval run (no model) adds its method as a row."""
    a = _write_run(tmp_path / "a", "ug", 0)
    b = _write_run(tmp_path / "b", "ug", 1)
    ev = tmp_path / "eval"
    ev.mkdir()
    (ev / "config.yaml").write_text(yaml.safe_dump({"method": {"name": "uls_knn"}}))
    m: dict = {}
    _write_method(ev, "uls_knn", 0.2, 0.4, m)
    (ev / "metrics.json").write_text(json.dumps(m))
    rep = compare([a, b, ev], tmp_path / "out", plots=False)
    methods = {r.method: r for r in rep.rows}
    assert methods["ug"].stats("test/ape_xy_rmse")[2] == 2
    assert methods["uls_knn"].kind == "baseline"


def test_a_prediction_over_other_data_is_in_that_scene_beside_its_baselines(multirun, tmp_path):
    """An nrio-predict run that names other data (``data=sim_x``) is in that data's scene, with
    the baselines nrio-eval ran there, grouped as its training run (model, seed); the splits it
    did not pass (``data.val=[]``) make no variant. Without other data it stays in its training
    run's scene."""
    from nrio.evaluation.compare import trained_run

    train_run = multirun / "experiment=tunnel,model=ug,seed=1"
    (train_run / "checkpoints").mkdir()
    ckpt = train_run / "checkpoints" / "best.ckpt"
    ckpt.write_bytes(b"")

    def write(run: Path, overrides: list[str], cfg: dict, method: str, xy: float, xyz: float):
        (run / ".hydra").mkdir(parents=True)
        (run / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
        (run / "config.yaml").write_text(yaml.safe_dump(cfg))
        metrics: dict = {}
        _write_method(run, method, xy, xyz, metrics)
        (run / "metrics.json").write_text(json.dumps(metrics))
        return run

    trained = {"trained": trained_run(ckpt, "ug")}
    pred = write(
        tmp_path / "pred",
        [f"ckpt={ckpt}", "data=sim_x", "data.train=[]", "data.val=[]"],
        trained,
        "ug",
        0.12,
        0.22,
    )
    same = write(tmp_path / "same", [f"ckpt={ckpt}"], trained, "ug", 0.13, 0.23)
    ev = write(
        tmp_path / "eval", ["method=uls", "data=sim_x"], {"method": {"name": "uls"}}, "uls", *ULS
    )
    run = read_run(pred)
    assert (run.scene, run.model, run.seed, run.variant) == ("sim_x", "ug", 1, "ug")
    assert read_run(ev).scene == "sim_x"
    assert (read_run(same).scene, read_run(same).variant) == ("tunnel", "ug")
    rep = compare([pred, ev], tmp_path / "out", plots=False)
    got = {(r.scene, r.kind, r.method) for r in rep.rows}
    assert got == {("sim_x", "model", "ug"), ("sim_x", "baseline", "uls")}
