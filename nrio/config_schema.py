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
# Hydra's instantiation keys, allowed in any section that builds an object
HYDRA_KEYS = ("_target_", "_partial_", "_recursive_", "_convert_", "_args_")
_NONNEG = (">= 0", lambda v: v >= 0)
_PROB = ("in [0, 1]", lambda v: 0 <= v <= 1)
_EPOCHS = (">= -1 (-1: no limit)", lambda v: v >= -1)


def _one_of(*choices: str) -> tuple:
    return (" or ".join(repr(c) for c in choices), lambda v: v in choices)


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
    "model": {
        "gn_range_sigma": _POSITIVE,
        "gn_huber": _POSITIVE,
        "gn_prior_sigma": _POSITIVE,
        "length_scale": _POSITIVE,
        "residual_scale": _POSITIVE,
        "max_speed": _POSITIVE,
        "max_accel_bias": _POSITIVE,
        "heading_gain": ("in (0, 1]", lambda v: 0 < v <= 1),
        "heading_huber": _POSITIVE,
        "max_heading_step": _POSITIVE,
        "process_noise": _POSITIVE,
        "start_pos_sigma": _POSITIVE,
        "velocity_gain": ("in (0, 1)", lambda v: 0 < v < 1),
        "bias_gain": ("in (0, 1)", lambda v: 0 < v < 1),
        "graph_layout": _one_of("dense", "sparse", "padded"),
        "rotation_correction": _one_of("graph", "ranging"),
        "correction_gain": _one_of("full", "learned"),
        "frame": _one_of("nominal", "world"),
    },
    "model.graph_net": {
        "hidden": _POSITIVE,
        "layers": _POSITIVE,
        "heads": _POSITIVE,
        "dropout": _PROB,
    },
    "model.inertial": {"feat_dim": _POSITIVE, "channels": _POSITIVE, "hidden": _POSITIVE},
    "loss": {"lambda_rel": _NONNEG, "rot_weight": _NONNEG},
    "prior_uls": {
        "residual": _one_of("squared", "range"),
        "robust": _one_of("huber", "cauchy"),
        "robust_scale": _POSITIVE,
        "max_dop": _POSITIVE,
        "max_residual": _POSITIVE,
        "min_anchors": _NONNEG,
        "max_iters": _POSITIVE,
        "side": ("-1 or +1", lambda v: v in (-1, 1)),
    },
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
    from nrio.lsq.uls import SolverOptions
    from nrio.models.fusion import RangingOdometry
    from nrio.models.inertial import InertialNet
    from nrio.models.measurement import GraphMeasurement
    from nrio.models.uwb_gat import UWBGraphNet
    from nrio.training.augment import AUGMENTATIONS
    from nrio.training.losses import CombinedLoss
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
    graph_net = schema_from_signature(
        UWBGraphNet.__init__,
        "GraphNetSchema",
        ("anchor_dim", "tag_dim", "body_dim", "out_dim"),
        CHECKS["model.graph_net"],
    )
    inertial = schema_from_signature(
        InertialNet.__init__, "InertialSchema", (), CHECKS["model.inertial"]
    )
    # RangingOdometry's own arguments and the options it routes to its graph
    parts = [
        schema_from_signature(fn, name, skip, CHECKS["model"])
        for fn, name, skip in (
            (RangingOdometry.__init__, "VariantSchema", ("graph_net", "inertial")),
            (GraphMeasurement.__init__, "GraphSchema", ("graph_net", "feat_dim", "with_variance")),
        )
    ]
    model = dataclasses.make_dataclass(
        "ModelSchema",
        [
            ("graph_net", graph_net, field(default=None)),
            ("inertial", inertial | None, field(default=None)),
        ],
        bases=tuple(parts),
    )
    loss = schema_from_signature(CombinedLoss.__init__, "LossSchema", (), CHECKS["loss"])
    prior_uls = schema_from_signature(
        SolverOptions.__init__, "PriorULSSchema", (), CHECKS["prior_uls"]
    )
    return {
        "windows": (windows, True),
        "module": (module, True),
        "augment": (augment, True),
        "ir": (IRSchema, True),  # before model, whose IR keys read it
        "model": (model, True),
        "loss": (loss, True),
        "prior_uls": (prior_uls, True),
        "data": (DataSchema, True),
        "trainer": (TrainerSchema, False),
    }


@dataclass
class DataSchema:
    """The keys of ``data`` (conf/data/folder.yaml, `nrio.data.splits.load_splits`)."""

    root: str | None = None
    train: list[str] | None = None
    val: list[str] | None = None
    test: list[str] | None = None
    cache: bool = True
    resample_hz: float | None = _f(None, _POSITIVE)
    resample_max_age_s: float = _f(0.25, _POSITIVE)


@dataclass
class IRSchema:
    """The keys of ``ir``: what the variants with an IMU alone read (conf/model/ir_ug.yaml)."""

    rotation_correction: str = _f("graph", CHECKS["model"]["rotation_correction"])
    correction_gain: str = _f("full", CHECKS["model"]["correction_gain"])


@dataclass
class TrainerSchema:
    """The keys of ``trainer`` that are checked (the rest goes to lightning.Trainer as is)."""

    max_epochs: int | None = _f(10, _EPOCHS)


_RANGE_BIAS = (
    "null, 'mean', 'median' or 'installation'",
    lambda v: v in ("mean", "median", "installation"),
)


@dataclass
class TopSchema:
    """Top-level scalar keys."""

    seed: int = 0
    threads: int | None = _f(None, _POSITIVE)
    ckpt_path: str | None = None
    range_bias: str | None = _f(None, _RANGE_BIAS)
    recipe: str = _f("full", _one_of("full", "paper"))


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
        if k in HYDRA_KEYS:
            continue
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
    elif typing.get_origin(tp) is list:
        if not isinstance(v, (list, tuple)):
            raise ConfigError(path, f"expected a list, got {_show(v)}")
        (item,) = typing.get_args(tp) or (Any,)
        for i, e in enumerate(v):
            _check_value(item, e, f"{path}[{i}]")


def _name(tp: Any) -> str:
    return {int: "an integer", float: "a number", str: "a string", bool: "true/false"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _show(v: Any) -> str:
    return f"{v!r} ({type(v).__name__})"


def checked_rotation_correction(model, value: str | None, key: str) -> str | None:
    """``value`` (None: keep the trained one) if ``model`` can take it as the rotation
    correction of its online passes (`RangingOdometry.rotation_correction`), else a
    `ConfigError` naming ``key`` (``ranging`` for a variant without an IMU). It only checks,
    so that a bad value fails before any work; the caller sets it when the passes come."""
    if value is None:
        return None
    try:
        model.check_rotation_correction(str(value))
    except ValueError as e:
        raise ConfigError(key, str(e)) from None
    return str(value)
