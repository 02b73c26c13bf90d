"""Configuration: TOML -> typed frozen dataclasses, validated once at the edge.

Every default lives in the dataclass it configures (``ModelParams``, ``SimConfig``, ...); a TOML
file only overrides. Errors name the key and the file (``ConfigError``): unknown keys, wrong types
and out-of-range values alike.

Simulation file layout (``configs/paper.toml``, ``configs/lag_field.toml``)::

    [model]          # flockctl.model.ModelParams fields ("field": the field law around "position")
    model = "position"
    radius_m = 7.5
    [sim]            # flockctl.sim.SimConfig fields (except model, plant, noise, field)
    agents = 50
    migrate_m_s = [1.0, 0.0]
    [plant]          # flockctl.model.plant.PlantParams (vehicle velocity tracking)
    lag_s = 1.0
    [noise]          # flockctl.model.plant.NoiseParams (position measurement noise)
    white_m = 0.02
    [field]          # flockctl.model.field.FieldParams (the field law's gains and limits)
    kp_s = 1.0
    [nav]            # flockctl.model.navigation.NavParams (how commands are flown: goto cruise, ramps)
    cruise_speed_m_s = 1.0
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

from flockctl.errors import ConfigError, ParameterError

T = TypeVar("T")
SECTIONS = ("model", "sim", "plant", "noise", "field", "nav")


def _replace(cfg, key: str, **changes):
    try:
        return dataclasses.replace(cfg, **changes)
    except ParameterError as exc:
        raise ConfigError(str(exc), key=key) from None


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a missing file or a syntax error is a ConfigError naming the file."""
    import tomllib  # here: ~5 ms of start-up that a run without a file does not pay

    p = Path(path)
    try:
        with open(p, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("file not found", file=str(p)) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"invalid TOML: {exc}", file=str(p)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not UTF-8 text (byte {exc.start}): a TOML file must be UTF-8",
                          file=str(p)) from None
    except IsADirectoryError:
        raise ConfigError("is a directory, not a TOML file", file=str(p)) from None
    except OSError as exc:
        raise ConfigError(f"cannot read: {exc}", file=str(p)) from None


def _check_type(value: Any, tp: Any, key: str, file: str | None) -> Any:
    """Check/convert one TOML value against a dataclass field annotation."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_type(value, a, key, file)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"invalid value {value!r}", key=key, file=file)
    if origin in (tuple,):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"expected an array, got {value!r}", key=key, file=file)
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_check_type(v, args[0], f"{key}[{i}]", file) for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"expected {len(args)} values, got {len(value)}", key=key, file=file)
        return tuple(_check_type(v, a, f"{key}[{i}]", file) for i, (v, a) in enumerate(zip(args, value)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"expected a number, got {value!r}", key=key, file=file)
        if not math.isfinite(value):
            raise ConfigError(f"must be finite, got {value!r}", key=key, file=file)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"expected an integer, got {value!r}", key=key, file=file)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"expected true or false, got {value!r}", key=key, file=file)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"expected a string, got {value!r}", key=key, file=file)
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"expected a table, got {value!r}", key=key, file=file)
        return build(tp, value, section=key, file=file)
    return value  # Any / unannotated


def build(
    cls: type[T],
    table: Mapping[str, Any],
    *,
    section: str = "",
    file: str | None = None,
    base: T | None = None,
    skip: tuple[str, ...] = (),
) -> T:
    """Build dataclass ``cls`` from a TOML table; unknown keys and bad values -> ConfigError.

    ``base`` supplies values for keys the table leaves out (else the dataclass defaults).
    """
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init and f.name not in skip}
    prefix = f"{section}." if section else ""
    unknown = sorted(set(table) - names)
    if unknown:
        raise ConfigError(
            f"unknown key (expected one of: {', '.join(sorted(names))})",
            key=prefix + unknown[0],
            file=file,
        )
    kwargs = {}
    for name, value in table.items():
        kwargs[name] = _check_type(value, hints[name], prefix + name, file)
    try:
        if base is not None:
            return dataclasses.replace(base, **kwargs)
        return cls(**kwargs)
    except ParameterError as exc:
        raise ConfigError(str(exc).split(": ", 1)[-1], key=prefix + exc.name, file=file) from None
    except ConfigError as exc:
        if exc.file is not None or exc.key is None:
            raise
        # the dataclass's own validation names its field: put it under this section and file
        raise ConfigError(str(exc).split(": ", 1)[-1], key=prefix + exc.key, file=file) from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc), key=section or None, file=file) from None


def load_sim_config(path: str | Path | None = None, **overrides: Any):
    """SimConfig from a TOML file (sections ``[model]`` and ``[sim]``), then CLI overrides.

    ``overrides`` are SimConfig fields, plus ``model_name`` for ``ModelParams.model``; None values
    are ignored.
    """
    from flockctl.model import ModelParams
    from flockctl.model.field import FieldParams
    from flockctl.model.plant import NoiseParams, PlantParams
    from flockctl.sim import SimConfig

    data: dict[str, Any] = {}
    file = None
    if path is not None:
        file = str(path)
        data = load_toml(path)
        unknown = sorted(set(data) - set(SECTIONS))
        if unknown:
            raise ConfigError(f"unknown section (expected {', '.join('[' + s + ']' for s in SECTIONS)})",
                              key=unknown[0], file=file)
        for sec in SECTIONS:
            if sec in data and not isinstance(data[sec], Mapping):
                raise ConfigError("expected a table", key=sec, file=file)
    model_table = dict(data.get("model", {}))
    model_name = overrides.pop("model_name", None)
    # ``model = "field"`` (file or --model) selects the field law around the position model.
    law = None
    if model_table.get("model") == "field":
        model_table.pop("model")
        law = "field"
    if model_name == "field":
        law, model_name = "field", "position"
    elif model_name is not None:
        law = "paper"
    model = build(ModelParams, model_table, section="model", file=file)
    if model_name is not None:
        try:
            model = model.with_(model=model_name)
        except ParameterError as exc:
            raise ConfigError(str(exc), key="--model") from None
    plant = build(PlantParams, dict(data.get("plant", {})), section="plant", file=file)
    noise = build(NoiseParams, dict(data.get("noise", {})), section="noise", file=file)
    fieldp = build(FieldParams, dict(data.get("field", {})), section="field", file=file)
    from flockctl.model.navigation import NavParams

    navp = build(NavParams, dict(data.get("nav", {})), section="nav", file=file)
    sim_table = dict(data.get("sim", {}))
    if law is not None and "law" not in sim_table:
        sim_table["law"] = law
    try:
        cfg = build(SimConfig, sim_table, section="sim", file=file,
                    skip=("model", "plant", "noise", "field", "nav"),
                    base=SimConfig(model=model, plant=plant, noise=noise, field=fieldp, nav=navp))
    except ConfigError:
        raise
    if law is not None and model_name is not None and cfg.law != law:
        cfg = _replace(cfg, "--model", law=law)
    changes = {k: v for k, v in overrides.items() if v is not None}
    # Plant / noise / field-law overrides from the command line.
    for group, cls_field, prefix in (("plant", "plant", "plant_"), ("noise", "noise", "noise_"),
                                     ("field", "field", "field_"), ("nav", "nav", "nav_")):
        sub = {k[len(prefix):]: changes.pop(k) for k in list(changes) if k.startswith(prefix)}
        if sub:
            try:
                cfg = dataclasses.replace(cfg, **{cls_field: dataclasses.replace(getattr(cfg, cls_field), **sub)})
            except ParameterError as exc:
                raise ConfigError(str(exc), key="--" + (prefix + exc.name).replace("_", "-")) from None
    if "model_reference" in changes:
        try:
            cfg = dataclasses.replace(cfg, model=cfg.model.with_(reference=changes.pop("model_reference")))
        except ParameterError as exc:
            raise ConfigError(str(exc), key="--reference") from None
    if "dt_s" in changes:
        try:
            cfg = dataclasses.replace(cfg, model=cfg.model.with_(dt_s=changes.pop("dt_s")))
        except ParameterError as exc:
            raise ConfigError(str(exc), key="--dt") from None
    try:
        return dataclasses.replace(cfg, **changes)
    except ParameterError as exc:
        raise ConfigError(str(exc), key="--" + exc.name.replace("_s", "").replace("_", "-")) from None
