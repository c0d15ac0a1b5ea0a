"""Schemas of the main keys of ``conf/train.yaml``, checked at start with the key named.

Hydra composes configs in struct mode: an override of a key that does not exist
(``nrio-train windows.windw=3``, ``nrio-train fo=1``) already fails before ``run`` starts. What
struct mode lets through is a value of the wrong type (``windows.window=abc`` is a string), a
value out of range (``windows.batch_size=0``) and keys added with ``+`` (``+module.lr=1``, which
``NRIOModule`` would reject only after the data are loaded). `validate_config` catches those,
naming the key::

    ConfigError: windows.window: expected an integer, got 'abc' (str)

The schemas are dataclasses built from the signatures of the constructors the sections feed
(``WindowDataModule``, ``NRIOModule``, the augmentations of ``AUGMENTATIONS``), so they follow those
signatures: annotations give the expected type (``X | None``: may be null) and `CHECKS` the
range of known keys.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from omegaconf import DictConfig, OmegaConf


class ConfigError(ValueError):
    """A config value is unknown, of the wrong type or out of range; ``key`` is its dotted path."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(f"{key}: {message}")


_POSITIVE = ("> 0", lambda v: v > 0)
_NONNEG = (">= 0", lambda v: v >= 0)
_PROB = ("in [0, 1]", lambda v: 0 <= v <= 1)
_EPOCHS = (">= -1 (-1: no limit)", lambda v: v >= -1)


def _f(default: Any, check: tuple | None = None):
    return field(default=default, metadata={"check": check} if check else {})


# Range checks by key; the keys and their types come from the constructors' signatures, so a
# new keyword argument of NRIOModule (say) is known here as soon as it exists.
CHECKS: dict[str, dict[str, tuple]] = {
    "windows": {
        "window": _POSITIVE,
        "stride": _POSITIVE,
        "batch_size": _POSITIVE,
        "val_window": _POSITIVE,
        "num_workers": _NONNEG,
    },
    "module": {
        "init_pos_sigma": _NONNEG,
        "init_yaw_sigma_deg": _NONNEG,
        "init_tilt_sigma_deg": _NONNEG,
        "init_uls_prob": _PROB,
        "init_vel_sigma": _NONNEG,
        "tbptt": _POSITIVE,
    },
    "augment.anchor_dropout": {"p": _PROB, "p_measurement": _PROB},
    "augment.anchor_outage": {
        "p": _PROB,
        "fraction": _PROB,
        "p_few": _PROB,
        "few_fraction": _PROB,
    },
    "augment.range_noise": {"sigma": _NONNEG},
    "augment.imu_bias": {"accel_sigma": _NONNEG, "gyro_sigma": _NONNEG},
}


def schema_from_signature(fn, name: str, skip: tuple[str, ...] = (), checks=None) -> type:
    """A dataclass schema of the keyword arguments of ``fn`` (types from its annotations)."""
    checks = checks or {}
    hints = typing.get_type_hints(fn)
    fields = []
    for p in inspect.signature(fn).parameters.values():
        if p.name in ("self", *skip) or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        meta = {"check": checks[p.name]} if p.name in checks else {}
        fields.append((p.name, hints.get(p.name, Any), field(default=None, metadata=meta)))
    return dataclasses.make_dataclass(name, fields)


@functools.cache
def section_schemas() -> dict[str, tuple[type, bool]]:
    """name -> (schema, unknown keys are errors), built from the constructors the keys feed."""
    from datamodules import WindowDataModule
    from nrio.training.augment import AUGMENTATIONS
    from nrio.training.module import NRIOModule

    windows = schema_from_signature(
        WindowDataModule.__init__,
        "WindowsSchema",
        ("data", "uls", "seed", "range_bias"),
        CHECKS["windows"],
    )
    module = schema_from_signature(
        NRIOModule.__init__,
        "ModuleSchema",
        ("model", "loss", "optimizer", "scheduler", "augment", "config"),
        CHECKS["module"],
    )
    augment = dataclasses.make_dataclass(
        "AugmentSchema",
        [
            (
                key,
                schema_from_signature(
                    cls.__init__, f"{cls.__name__}Schema", (), CHECKS.get(f"augment.{key}")
                )
                | None,
                field(default=None),
            )
            for key, cls in AUGMENTATIONS.items()
        ],
    )
    return {
        "windows": (windows, True),
        "module": (module, True),
        "augment": (augment, True),
        "trainer": (TrainerSchema, False),
    }


@dataclass
class TrainerSchema:
    """The keys of ``trainer`` that are checked (the rest goes to lightning.Trainer as is)."""

    max_epochs: int | None = _f(10, _EPOCHS)


_RANGE_BIAS = (
    "null, 'mean', 'median' or 'installation'",
    lambda v: v in ("mean", "median", "installation"),
)
_IR_ROTATION = ("null, 'graph', 'none' or 'ranging'", lambda v: v in ("graph", "none", "ranging"))


@dataclass
class TopSchema:
    """Top-level scalar keys."""

    seed: int = 0
    threads: int | None = _f(None, _POSITIVE)
    ckpt_path: str | None = None
    range_bias: str | None = _f(None, _RANGE_BIAS)
    ir_rotation_correction: str | None = _f(None, _IR_ROTATION)


def validate_config(cfg: DictConfig | Mapping) -> None:
    """Check the main keys of a composed training config.

    Raises:
        ConfigError: naming the first offending key (dotted path), what was expected and what
            was found.
    """
    for key, (schema, strict) in section_schemas().items():
        value = _get(cfg, key)
        if value is None:
            continue
        _check(schema, value, key, strict)
    top = {f.name: _get(cfg, f.name) for f in dataclasses.fields(TopSchema) if _has(cfg, f.name)}
    _check(TopSchema, top, "", strict=False)


def _has(cfg, key: str) -> bool:
    return key in cfg


def _get(cfg, key: str):
    if key not in cfg:
        return None
    if isinstance(cfg, DictConfig):
        node = cfg._get_node(key)
        try:
            if OmegaConf.is_config(node):
                return OmegaConf.to_container(node, resolve=True)
            return cfg[key]
        except Exception as e:  # an interpolation that cannot resolve
            raise ConfigError(key, f"cannot resolve: {e}") from None
    return cfg[key]


def _check(schema: type, value: Any, prefix: str, strict: bool) -> None:
    if not isinstance(value, Mapping):
        raise ConfigError(prefix, f"expected a mapping of keys, got {_show(value)}")
    hints = typing.get_type_hints(schema)
    fields = {f.name: f for f in dataclasses.fields(schema)}
    for k, v in value.items():
        path = f"{prefix}.{k}" if prefix else str(k)
        if k not in fields:
            if strict:
                raise ConfigError(path, f"unknown key; known keys: {sorted(fields)}")
            continue
        _check_value(hints[k], v, path)
        check = fields[k].metadata.get("check")
        if check is not None and v is not None and not dataclasses.is_dataclass(hints[k]):
            what, ok = check
            if not ok(v):
                raise ConfigError(path, f"must be {what}, got {v!r}")


def _check_value(tp: Any, v: Any, path: str) -> None:
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return
        (tp,) = [a for a in args if a is not type(None)]
    if v is None:
        raise ConfigError(path, f"must not be null (expected {_name(tp)})")
    if dataclasses.is_dataclass(tp):
        _check(tp, v, path, strict=True)
    elif tp is bool:
        if not isinstance(v, bool):
            raise ConfigError(path, f"expected true or false, got {_show(v)}")
    elif tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(path, f"expected an integer, got {_show(v)}")
    elif tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(path, f"expected a number, got {_show(v)}")
        if not math.isfinite(v):
            raise ConfigError(path, f"expected a finite number, got {v!r}")
    elif tp is str:
        if not isinstance(v, str):
            raise ConfigError(path, f"expected a string, got {_show(v)}")


def _name(tp: Any) -> str:
    return {int: "an integer", float: "a number", str: "a string", bool: "true/false"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _show(v: Any) -> str:
    return f"{v!r} ({type(v).__name__})"
