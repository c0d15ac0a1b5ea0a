"""Config errors fail at start with the key named: Hydra's struct mode for unknown keys, the
schemas of nrio.config_schema for types, ranges and ``+``-added keys."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException

from nrio.config import config_dir
from nrio.config_schema import ConfigError, validate_config

CONF = Path(config_dir())


def _compose(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("train", overrides=overrides)


def _choices(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


@pytest.mark.parametrize("model", _choices("model"))
@pytest.mark.parametrize("extra", [[], ["debug=smoke"]])
def test_shipped_configs_validate(model, extra):
    for exp in _choices("experiment"):
        validate_config(_compose([f"model={model}", f"experiment={exp}", *extra]))


@pytest.mark.parametrize(
    "override", ["windws.window=3", "windows.windw=3", "module.lr=0.1", "fo=1"]
)
def test_unknown_keys_are_rejected_by_hydra_struct_mode(override):
    with pytest.raises(ConfigCompositionException) as e:
        _compose([override])
    assert f"Could not override '{override.split('=')[0]}'" in str(e.value)


@pytest.mark.parametrize(
    "override,key,word",
    [
        ("windows.window=abc", "windows.window", "integer"),
        ("windows.window=2.5", "windows.window", "integer"),
        ("windows.batch_size=0", "windows.batch_size", "> 0"),
        ("windows.val_window=null", None, None),  # allowed: defaults to window
        ("+windows.shuffle=true", "windows.shuffle", "unknown key"),
        ("module.init_uls_prob=1.5", "module.init_uls_prob", "in [0, 1]"),
        ("module.init_pos_sigma=fast", "module.init_pos_sigma", "number"),
        ("module.tbptt=0", "module.tbptt", "> 0"),
        ("+module.lr=0.1", "module.lr", "unknown key"),
        ("augment.range_noise.sigma=-1", "augment.range_noise.sigma", ">= 0"),
        ("+augment.range_noise.sgima=1", "augment.range_noise.sgima", "unknown key"),
        ("augment.anchor_dropout=null", None, None),  # allowed: augmentation off
        ("+augment.flip=1", "augment.flip", "unknown key"),
        ("trainer.max_epochs=ten", "trainer.max_epochs", "integer"),
        ("trainer.max_epochs=-5", "trainer.max_epochs", ">= -1"),
        ("seed=abc", "seed", "integer"),
        ("seed=true", "seed", "integer"),
        ("threads=0", "threads", "> 0"),
        ("threads=2", None, None),
        ("ckpt_path=3", "ckpt_path", "string"),
        ("range_bias=max", "range_bias", "'median' or 'installation'"),
        ("range_bias=mean", None, None),
        ("+ir_rotation_correction=yaw", "ir_rotation_correction", "'ranging'"),
    ],
)
def test_bad_values_fail_with_the_key_named(override, key, word):
    cfg = _compose([override])
    if key is None:
        validate_config(cfg)
        return
    with pytest.raises(ConfigError) as e:
        validate_config(cfg)
    assert e.value.key == key and str(e.value).startswith(key + ":") and word in str(e.value)


@pytest.mark.parametrize(
    "model, expected", [("ir_ulsg", "ranging"), ("ir_ug", "ranging"), ("ug", "graph")]
)
def test_one_key_sets_the_ir_variants_orientation(model, expected):
    """``ir_rotation_correction=ranging`` reaches the IR variants only (a sweep over all four
    variants can take it); an explicit ``model.rotation_correction`` wins; without it the
    graph's rotation stays."""
    ranging = ["experiment=indoor", f"model={model}", "+ir_rotation_correction=ranging"]
    assert _compose(ranging).model.rotation_correction == expected
    assert _compose(["experiment=indoor", f"model={model}"]).model.rotation_correction == "graph"
    if model != "ug":
        cfg = _compose([*ranging, "model.rotation_correction=none"])
        assert cfg.model.rotation_correction == "none"


@pytest.mark.parametrize(
    "experiment, model, rotation, bias, gain, height_prior, gn_step",
    [
        # conf/experiment_model/outdoor_ir_ulsg.yaml
        ("outdoor", "ir_ulsg", "ranging", "installation", "learned", True, True),
        ("outdoor", "ir_ug", "graph", None, "full", False, False),
        ("outdoor", "ulsg", "graph", None, None, False, False),
        # conf/experiment_model/tunnel_ir_ulsg.yaml and tunnel_ir_ug.yaml
        ("tunnel", "ir_ulsg", "ranging", None, "full", False, True),
        ("tunnel", "ir_ug", "ranging", None, "full", False, False),
        ("tunnel", "ulsg", "graph", None, None, False, False),
        ("indoor", "ir_ulsg", "graph", None, "full", False, False),
    ],
)
def test_experiment_model_defaults_reach_their_variant_alone(
    experiment, model, rotation, bias, gain, height_prior, gn_step
):
    """conf/experiment_model/<experiment>_<model>.yaml sets what one experiment decided for one
    variant; the other variants and experiments keep theirs, and the command line wins."""
    cfg = _compose([f"experiment={experiment}", f"model={model}"])
    assert cfg.model.get("rotation_correction") == rotation
    assert cfg.range_bias == bias
    assert cfg.model.get("correction_gain") == gain
    assert cfg.model.start_height_prior == height_prior
    assert cfg.model.get("start_pos_sigma", 1.0) == (2.0 if height_prior else 1.0)
    assert cfg.model.prior_gn_step == gn_step
    assert cfg.threads == (None if experiment == "indoor" else 1)  # small per-step ops
    # the compiled training step: decided for outdoor IR-ULSG only (rule 28)
    assert cfg.module.compile == (experiment == "outdoor" and model == "ir_ulsg")
    # the weights' moving average: decided for tunnel IR-ULSG only (rule 38)
    ema = 0.98 if (experiment, model) == ("tunnel", "ir_ulsg") else None
    assert cfg.callbacks.ema.decay == ema
    validate_config(cfg)
    if model == "ir_ulsg" and experiment != "indoor":
        cfg = _compose(
            [
                f"experiment={experiment}",
                "model=ir_ulsg",
                "range_bias=null",
                "model.rotation_correction=graph",
                "model.correction_gain=full",
                "model.start_height_prior=false",
            ]
        )
        assert cfg.range_bias is None and cfg.model.rotation_correction == "graph"
        assert cfg.model.correction_gain == "full" and not cfg.model.start_height_prior
        cfg = _compose(
            [f"experiment={experiment}", "model=ir_ulsg", "+ir_rotation_correction=none"]
        )
        assert cfg.model.rotation_correction == "none"


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)
