"""Typed stage configurations: frozen dataclasses, canonical serialisation and ``key=value`` overrides.

Parameters reach a stage's config by name: a global parameter ``seed=3`` sets the field ``seed`` of every stage
in the graph that has one; a qualified parameter ``explore.seed=3`` sets only that stage's field.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from pipeline.errors import ConfigError, UsageError


def canonical_json(obj: Any) -> str:
    """Canonical JSON (sorted keys, no whitespace, UTF-8) of plain data or a dataclass."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = config_to_dict(obj)
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain-data dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=_default))


def _default(o: Any) -> Any:
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not serialisable: {type(o).__name__}")


def parse_assignments(items: list[str]) -> dict[str, str]:
    """Parse ``key=value`` strings from the command line.

    Raises:
        UsageError: an item has no ``=`` or an empty key.
    """
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"parameter {item!r} is not of the form key=value")
        out[key.strip()] = value.strip()
    return out


def load_config_file(path: Path) -> dict[str, Any]:
    """Read a TOML config file: top-level keys are global parameters, ``[stage]`` tables qualified ones.

    Raises:
        UsageError: the file is missing or not valid TOML.
    """
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"{path}: invalid TOML: {e}") from None
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            for sub, v in value.items():
                flat[f"{key}.{sub}"] = v
        else:
            flat[key] = value
    return flat


def coerce(value: Any, tp: Any, field: str) -> Any:
    """Convert a parameter (often a string from the command line) to a dataclass field's type.

    Raises:
        ConfigError: the value cannot be converted, naming ``field``.
    """
    origin = get_origin(tp)
    if origin is Literal:
        choices = get_args(tp)
        for c in choices:
            if value == c or (isinstance(value, str) and str(c) == value):
                return c
        raise ConfigError(f"{field}: {value!r} is not one of {', '.join(map(str, choices))}")
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null", "")):
            if type(None) in get_args(tp):
                return None
        errors = []
        for a in args:
            try:
                return coerce(value, a, field)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{field}: cannot convert {value!r}")
    if origin in (tuple, list):
        inner = get_args(tp)[0] if get_args(tp) else str
        if isinstance(value, str):
            items: list[Any] = [v for v in value.split(",") if v.strip()] if value.strip() else []
        elif isinstance(value, (list, tuple)):
            items = list(value)
        else:
            raise ConfigError(f"{field}: expected a list, got {value!r}")
        return tuple(coerce(v, inner, field) for v in items)
    try:
        if tp is bool:
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on"):
                return True
            if isinstance(value, str) and value.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(value)
        if tp is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError(value)
            return int(value)
        if tp is float:
            return float(value)
        if tp is str:
            return str(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{field}: {value!r} is not a valid {tp.__name__}") from None
    return value


def build_config(cls: type, stage: str, params: Mapping[str, Any]) -> tuple[Any, set[str]]:
    """Instantiate a stage's frozen config dataclass from parameters.

    Args:
        cls: the config dataclass.
        stage: the stage's name (for qualified keys ``stage.field``).
        params: global and qualified parameters.

    Returns:
        The config and the set of parameter keys it consumed.

    Raises:
        ConfigError: a value is invalid (the dataclass's ``__post_init__`` may raise too).
    """
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    used: set[str] = set()
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        for key in (f.name, f"{stage}.{f.name}", *f.metadata.get("aliases", ())):
            if key in params:
                kwargs[f.name] = coerce(params[key], hints[f.name], f"{stage}.{f.name}")
                used.add(key)
    try:
        cfg = cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{stage}: {e}") from None
    return cfg, used


def check_range(stage: str, name: str, value: float, lo: float | None = None, hi: float | None = None) -> None:
    """Raise :class:`ConfigError` naming ``stage.name`` unless ``lo <= value <= hi``."""
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        rng = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
        raise ConfigError(f"{stage}.{name}: {value!r} is outside {rng}")
