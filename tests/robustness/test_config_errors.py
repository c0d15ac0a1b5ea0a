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
        ("ir.rotation_correction=yaw", "ir.rotation_correction", "'ranging'"),
        ("ir.correction_gain=half", "ir.correction_gain", "'learned'"),
        ("model.rotation_correction=yaw", "model.rotation_correction", "'ranging'"),
        ("model.length_scale=-1", "model.length_scale", "> 0"),
        ("model.use_ls=maybe", "model.use_ls", "true or false"),
        ("+model.use_lss=true", "model.use_lss", "unknown key"),
        ("model.graph_net.hidden=wide", "model.graph_net.hidden", "integer"),
        ("+model.graph_net.head=2", "model.graph_net.head", "unknown key"),
        ("model.graph_layout=fast", "model.graph_layout", "'padded'"),
        ("model.frame=body", "model.frame", "'world'"),
        ("loss.lambda_rel=-1", "loss.lambda_rel", ">= 0"),
        ("+loss.lambda_abs=1", "loss.lambda_abs", "unknown key"),
        ("data.resample_hz=0", "data.resample_hz", "> 0"),
        ("data.train=fast", "data.train", "list"),
        ("+data.trian=[a]", "data.trian", "unknown key"),
        ("recipe=paper", None, None),
        ("prior_uls.residual=cubic", "prior_uls.residual", "'range'"),
        ("+prior_uls.max_residual=-1", "prior_uls.max_residual", "> 0"),
        ("+prior_uls.max_residul=0.3", "prior_uls.max_residul", "unknown key"),
        ("+prior_uls.side=0", "prior_uls.side", "-1 or +1"),
        ("+prior_uls.robust=huber", None, None),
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


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)
