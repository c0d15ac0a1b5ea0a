"""The recipe group: the variants of one experiment differ by the model alone, and
``recipe=paper`` is the paper's design for all of them."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from nrio.config import config_dir
from nrio.config_schema import validate_config

CONF = Path(config_dir())
EXPERIMENTS = sorted(p.stem for p in (CONF / "experiment").glob("*.yaml"))
VARIANTS = ("ug", "ulsg", "ir_ug", "ir_ulsg")


def _compose(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("train", overrides=overrides)


def _job(cfg) -> dict:
    """The job config as ``--cfg job`` prints it, the model resolved (its IR keys read ``ir``)."""
    job = OmegaConf.to_container(cfg, resolve=False)
    job["model"] = OmegaConf.to_container(cfg.model, resolve=True)
    return job


@pytest.mark.parametrize("recipe", ["full", "paper"])
@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_the_variants_of_an_experiment_differ_under_model_alone(experiment, recipe):
    jobs = {
        m: _job(_compose([f"experiment={experiment}", f"model={m}", f"recipe={recipe}"]))
        for m in VARIANTS
    }
    ref = {k: v for k, v in jobs["ug"].items() if k != "model"}
    for m, job in jobs.items():
        assert {k: v for k, v in job.items() if k != "model"} == ref, m
        assert job["model"]["name"] == m
    # what the IR variants share with UG / ULSG is the same value too, but for the
    # orientation, which without an IMU is the graph's
    imu_only = {"name", "use_ls", "rotation_correction"}
    shared = set(jobs["ug"]["model"]) & set(jobs["ir_ulsg"]["model"]) - imu_only
    assert jobs["ug"]["model"]["rotation_correction"] == "graph"
    for key in shared:
        assert jobs["ug"]["model"][key] == jobs["ir_ulsg"]["model"][key], key
    assert jobs["ulsg"]["model"] == dict(jobs["ug"]["model"], name="ulsg", use_ls=True)
    assert jobs["ir_ug"]["model"] == dict(jobs["ir_ulsg"]["model"], name="ir_ug", use_ls=False)


@pytest.mark.parametrize("experiment", EXPERIMENTS)
@pytest.mark.parametrize("model", VARIANTS)
def test_recipe_paper_is_the_papers_design(experiment, model):
    cfg = _compose([f"experiment={experiment}", f"model={model}", "recipe=paper"])
    validate_config(cfg)
    assert cfg.recipe == "paper" and cfg.range_bias is None
    m = cfg.model
    assert not (m.ls_rotation or m.prior_residual or m.prior_gn_step or m.start_height_prior)
    assert m.rotation_correction == "graph" and m.get("correction_gain", "full") == "full"
    assert cfg.loss.lambda_rel == 1.0 and cfg.callbacks.ema.decay is None
    assert cfg.prior_uls.max_residual == 1.0
    # the scene stays the experiment's
    full = _compose([f"experiment={experiment}", f"model={model}"])
    assert full.recipe == "full"
    assert m.length_scale == full.model.length_scale and cfg.windows == full.windows
    assert cfg.trainer.max_epochs == full.trainer.max_epochs


@pytest.mark.parametrize(
    "experiment, rotation, gain, bias, gn_step, height_prior, ema, compiled",
    [
        ("indoor", "graph", "full", "mean", False, False, None, False),
        ("outdoor", "ranging", "learned", "installation", True, True, None, True),
        ("tunnel", "ranging", "full", None, True, False, 0.98, False),
        ("rover", "graph", "full", "mean", False, False, None, False),
    ],
)
def test_recipe_full_reaches_every_variant(
    experiment, rotation, gain, bias, gn_step, height_prior, ema, compiled
):
    """The experiment's design for all four variants; what needs an IMU for the IR ones."""
    for model in VARIANTS:
        cfg = _compose([f"experiment={experiment}", f"model={model}"])
        validate_config(cfg)
        assert cfg.range_bias == bias
        assert cfg.model.prior_gn_step == gn_step
        assert cfg.model.start_height_prior == height_prior
        assert cfg.callbacks.ema.decay == ema and cfg.module.compile == compiled
        imu = model.startswith("ir_")
        assert cfg.model.rotation_correction == (rotation if imu else "graph")
        assert cfg.model.get("correction_gain") == (gain if imu else None)


def test_the_command_line_wins_over_the_recipe_and_ir():
    cfg = _compose(["experiment=outdoor", "model=ir_ulsg", "ir.rotation_correction=graph"])
    assert cfg.model.rotation_correction == "graph"  # outdoors the IR variants' is ranging
    cfg = _compose(["experiment=indoor", "model=ug", "ir.rotation_correction=ranging"])
    assert cfg.model.rotation_correction == "graph"  # ir.* is for the IR variants alone
    cfg = _compose(
        [
            "experiment=outdoor",
            "model=ir_ulsg",
            "recipe=paper",
            "model.prior_gn_step=true",
            "range_bias=mean",
        ]
    )
    assert cfg.model.prior_gn_step and cfg.range_bias == "mean"
    cfg = _compose(["experiment=tunnel", "model=ir_ug", "model.rotation_correction=graph"])
    assert cfg.model.rotation_correction == "graph"
