"""Typed stage configurations: frozen dataclasses, canonical serialisation and ``key=value`` overrides.

A stage config holds the library configs it drives as nested frozen dataclasses (``RolloutConfig.navigator`` is
a :class:`pipeline.vnm.navigate.NavigatorConfig`), so each default is written once. Parameters reach a config
by key: a qualified key ``stage.field`` or ``stage.lib.field`` (any depth, e.g. ``rollout.navigator.mppi.horizon``)
sets one field of one stage; a bare key is allowed only for the :data:`GLOBAL_KEYS` (``seed=3``) and sets that
top-level field of every stage in the graph that has one. A qualified key wins over a global one.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import tomllib
import types
import typing
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from pipeline.errors import ConfigError, UsageError

GLOBAL_KEYS: dict[str, str] = {
    "env": "the environment: tiny|small|medium|large|train-<k>|val-<k> or a mesh path (every stage of one graph "
           "works in one scene)",
    "db_size": "images in the exploration DB (explore; the sweep's cells set it per cell)",
    "seed": "seed of every stage that has one (one stage's own: STAGE.seed)",
    "trials": "episodes (episodes; sweep and tracking: per cell or scene)",
    "method": "navigation method: the targets, rollout and evaluate stages must agree on it",
    "width": "camera image width (px): the DB, the episodes' views, the targets and the robot share the camera",
    "height": "camera image height (px), shared as width",
    "hfov_deg": "camera horizontal field of view (deg), shared as width",
    "cam_height": "camera height above the floor (m), shared as width",
    "antialias": "supersampling factor of the simulator's renders, shared as width",
    "log": "a recorded robot log the DB comes from instead of the simulator (explore reads it; localize then "
           "has no scene to score against)",
}
"""The parameters a bare ``key=value`` may set: fields that several stages of one graph must agree on. Each
sets the top-level field of that name in every stage that has one; everything else is ``stage.key``."""

FIXED = "fixed"
"""Field metadata key of a nested config field: the sub-fields (dotted, relative to it) that the stage sets
itself at run time (a per-episode seed, a scale read from an input), so they are not parameters."""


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
    """Read a TOML config file: top-level keys are global parameters, ``[stage]`` tables (and nested
    ``[stage.lib]`` tables or dotted keys) qualified ones, flattened to ``stage.lib.key``.

    Raises:
        UsageError: the file is missing or not valid TOML.
    """
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"{path}: invalid TOML: {e}") from None
    return flatten(data)


def flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested tables (dicts) as one dict of dotted keys: ``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    flat: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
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


@functools.cache
def field_types(cls: type) -> dict[str, Any]:
    """``{field: type}`` of a config dataclass, its annotations resolved (cached per class: do not mutate).

    A stage module imports its library configs only under ``TYPE_CHECKING`` (they pull in torch, open3d...),
    so an annotation that does not resolve in the module takes the type of the field's default, which is how
    a nested config field is recognised (its ``default_factory`` imports the library when called).
    """
    try:
        return typing.get_type_hints(cls)
    except NameError:
        pass
    out: dict[str, Any] = {}
    for klass in reversed(cls.__mro__):
        module = sys.modules.get(klass.__module__)
        ns = dict(vars(module)) if module is not None else {}
        for name, ann in klass.__dict__.get("__annotations__", {}).items():
            try:
                out[name] = eval(ann, ns, dict(vars(klass))) if isinstance(ann, str) else ann  # noqa: S307
            except NameError:
                out[name] = None
    for f in dataclasses.fields(cls):
        if out.get(f.name) is None:
            d = _field_default(f)
            out[f.name] = type(d) if dataclasses.is_dataclass(d) else Any
    return out


def is_config(tp: Any) -> bool:
    """True when a field's type is itself a config dataclass (a nested config)."""
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


_FACTORY_DEFAULTS: dict[int, Any] = {}


def _field_default(f: dataclasses.Field[Any]) -> Any:
    """A field's default; a ``default_factory``'s value is made once and shared (config values are frozen)."""
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        key = id(f)
        if key not in _FACTORY_DEFAULTS:
            _FACTORY_DEFAULTS[key] = (f, f.default_factory())  # f kept alive so that its id stays its own
        return _FACTORY_DEFAULTS[key][1]
    return dataclasses.MISSING


def _sub_fixed(fixed: frozenset[str], f: dataclasses.Field[Any]) -> frozenset[str]:
    """The fixed sub-fields below nested field ``f``: those named in its metadata and those inherited."""
    inherited = {p[len(f.name) + 1:] for p in fixed if p.startswith(f.name + ".")}
    return frozenset(inherited | set(f.metadata.get(FIXED, ())))


@dataclass(frozen=True)
class Param:
    """One settable field of a stage config (a leaf; nested configs are walked into).

    Attributes:
        key: the dotted path below the stage (``navigator.mppi.horizon``).
        type: the field's type.
        default: the field's default (as the stage's config sets it).
        doc: the field's one-line doc from its class's docstring (``Attributes:`` or ``Args:`` section).
        aliases: extra keys that set it (field metadata ``aliases``; top-level fields only).
        fixed: set by the stage at run time, not a parameter.
    """

    key: str
    type: Any
    default: Any
    doc: str
    aliases: tuple[str, ...] = ()
    fixed: bool = False


def parameters(cls: type, _prefix: str = "", _default: Any = None,
               _fixed: frozenset[str] = frozenset()) -> Iterator[Param]:
    """Every leaf field of config class ``cls``, nested configs by their full dotted key, in field order."""
    hints = field_types(cls)
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        default = getattr(_default, f.name) if _default is not None else _field_default(f)
        tp = hints[f.name]
        if is_config(tp):
            sub = _sub_fixed(_fixed, f)
            if f.name in _fixed:  # the whole nested config is set by the stage
                sub = frozenset(p.key for p in parameters(tp))
            yield from parameters(tp, f"{_prefix}{f.name}.", default, sub)
            continue
        aliases = tuple(f.metadata.get("aliases", ())) if not _prefix else ()
        yield Param(f"{_prefix}{f.name}", tp, default, docs.get(f.name, ""), aliases, f.name in _fixed)


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field: one-line doc}`` from the Google-style ``Attributes:`` (or ``Args:``) section of a class's
    docstring, inherited ones included; an entry may name several fields (``odom_noise_v, odom_noise_w: ...``).
    The doc is the entry's first sentence."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        doc = klass.__dict__.get("__doc__") or ""
        out.update(_parse_attributes(doc))
    return out


def _parse_attributes(doc: str) -> dict[str, str]:
    lines = doc.expandtabs().splitlines()
    out: dict[str, str] = {}
    in_section = False
    entry_indent = -1
    names: list[str] = []
    text: list[str] = []

    def flush() -> None:
        if names:
            joined = " ".join(t.strip() for t in text).strip()
            first = joined.split(". ")[0].rstrip(".")
            for n in names:
                out[n] = first
        names.clear()
        text.clear()

    for raw in lines:
        line = raw.rstrip()
        stripped = line.strip()
        if stripped in ("Attributes:", "Args:") or line.lstrip('"').strip() in ("Attributes:", "Args:"):
            flush()
            in_section, entry_indent = True, -1
            continue
        if not in_section:
            continue
        if not stripped:
            continue
        indent = len(line) - len(line.lstrip())
        head, colon, rest = stripped.partition(":")
        candidates = [h.strip() for h in head.split(",")]
        is_entry = bool(colon) and all(c.isidentifier() for c in candidates) and (
            entry_indent < 0 or indent <= entry_indent)
        if is_entry:
            flush()
            entry_indent = indent
            names.extend(candidates)
            text.append(rest)
        elif entry_indent >= 0 and indent >= entry_indent:
            text.append(stripped)  # a continuation line (some wrap at the entries' own indent)
        else:
            flush()
            in_section = stripped.endswith(":") and stripped[:-1] in ("Attributes", "Args")
    flush()
    return out


def _instantiate(cls: type, kwargs: Mapping[str, Any], where: str, base: Any = None) -> Any:
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from None


def build_config(cls: type, stage: str, params: Mapping[str, Any]) -> tuple[Any, set[str]]:
    """Instantiate a stage's frozen config dataclass from parameters.

    A top-level field takes its global key (if it is one of :data:`GLOBAL_KEYS`), then ``stage.field``, then
    its aliases (the last one given wins); a field of a nested config takes ``stage.lib.field`` only.

    Args:
        cls: the config dataclass.
        stage: the stage's name (for qualified keys ``stage.field``).
        params: global and qualified parameters.

    Returns:
        The config and the set of parameter keys it consumed.

    Raises:
        ConfigError: a value is invalid (the dataclasses' ``__post_init__`` may raise too).
    """
    used: set[str] = set()

    def build(klass: type, prefix: str, base: Any, fixed: frozenset[str]) -> Any:
        hints = field_types(klass)
        kwargs: dict[str, Any] = {}
        for f in dataclasses.fields(klass):
            if not f.init:
                continue
            tp = hints[f.name]
            if f.name in fixed:
                continue
            if is_config(tp):
                sub_base = getattr(base, f.name) if base is not None else _field_default(f)
                sub = build(tp, f"{prefix}{f.name}.", sub_base, _sub_fixed(fixed, f))
                if sub is not sub_base:
                    kwargs[f.name] = sub
                continue
            keys: list[str] = []
            if not prefix:
                keys += [f.name] if f.name in GLOBAL_KEYS else []
            keys.append(f"{stage}.{prefix}{f.name}")
            if not prefix:
                keys += list(f.metadata.get("aliases", ()))
            for key in keys:
                if key in params:
                    kwargs[f.name] = coerce(params[key], tp, f"{stage}.{prefix}{f.name}")
                    used.add(key)
        if prefix and not kwargs:
            return base
        return _instantiate(klass, kwargs, f"{stage}{'.' + prefix.rstrip('.') if prefix else ''}",
                            base if prefix else None)

    cfg = build(cls, "", None, frozenset())
    return cfg, used


def config_from_dict(cls: type, data: Mapping[str, Any], where: str = "") -> Any:
    """Rebuild a config dataclass, nested configs included, from :func:`config_to_dict`'s plain data (as stored
    in a manifest). Missing fields take their defaults.

    Raises:
        ConfigError: a field the class does not have, or an invalid value.
    """
    hints = field_types(cls)
    names = {f.name: f for f in dataclasses.fields(cls) if f.init}
    where = where or cls.__name__
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{where}: no field {', '.join(map(repr, unknown))}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        tp = hints[name]
        if is_config(tp) and isinstance(value, Mapping):
            kwargs[name] = config_from_dict(tp, value, f"{where}.{name}")
        else:
            kwargs[name] = coerce(value, tp, f"{where}.{name}")
    return _instantiate(cls, kwargs, where)


def qualified_keys(stage: str, cls: type) -> dict[str, Param]:
    """``{stage.key: Param}`` of every leaf field of a stage's config (fixed ones included)."""
    return {f"{stage}.{p.key}": p for p in parameters(cls)}


def check_range(stage: str, name: str, value: float, lo: float | None = None, hi: float | None = None) -> None:
    """Raise :class:`ConfigError` naming ``stage.name`` unless ``lo <= value <= hi``."""
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        rng = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
        raise ConfigError(f"{stage}.{name}: {value!r} is outside {rng}")
