"""Stage declarations: the registry, dependencies and the context a stage function runs in.

A stage is a function ``fn(ctx, cfg) -> None`` from input artefacts and a frozen config dataclass to output
artefacts, registered with :func:`stage`. It reads inputs only through ``ctx.input(name)`` and writes only into
``ctx.out_dir`` (its main MCAP through ``ctx.writer()``). Everything else (caching, locking, atomic
publication, executors) is the runner's job.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.config import config_to_dict
from pipeline.core import progress as _progress
from pipeline.errors import UsageError
from pipeline.io.mcap_io import McapReader, McapWriter


@dataclass(frozen=True)
class Dep:
    """An input edge: the artefact of ``stage``, resolved with the current parameters plus ``params``."""

    stage: str
    params: Mapping[str, Any] = field(default_factory=dict)


DepsFn = Callable[[Any], Mapping[str, Dep]]


@dataclass(frozen=True)
class StageSpec:
    """A registered stage.

    Attributes:
        name: target name on the command line.
        fn: the stage function ``fn(ctx, cfg)``.
        config: frozen dataclass type of its config.
        deps: inputs as a function of the config: ``{input name: Dep}``.
        version: bumped by hand when results change for reasons the source hash cannot see.
        code: modules/packages whose source is part of the cache key (the stage's own module always is), with
            every module they import, transitively (:func:`pipeline.core.hashing.code_closure`).
        code_for: more such modules as a function of the config (e.g. the ``targets`` stage's method module,
            which it imports by name): the key covers the code this config can execute, not every variant's.
        libs: distributions whose versions are part of the cache key.
        topics: ``{topic: schema}`` the main artefact must contain (checked after the run and when read).
        description: one line for ``pipeline ls``/``--help``.
        external: digests of files outside the cache that the config points at (e.g. a user's mesh), as a
            function of the config; part of the cache key so that editing such a file reruns the stage.
        operational: config fields that change how the stage runs, not what it makes (where a resumable
            training state lives, a time budget): left out of the cache key, so a run that sets them finds the
            artefact of one that did not. The stage must make the same bytes whatever their values.
        resources: what one run of the stage asks a cluster scheduler for, as a function of the config
            (``{"num_cpus": 2, "memory": bytes, "num_gpus": 1}``, Ray's names; missing keys: 1 CPU, no
            memory reservation, no GPU). Only the Ray executor reads it; never part of the cache key.
    """

    name: str
    fn: Callable[[StageContext, Any], None]
    config: type
    deps: DepsFn
    version: str
    code: tuple[str, ...]
    libs: tuple[str, ...]
    topics: Mapping[str, str]
    description: str
    external: Callable[[Any], Mapping[str, str]] | None = None
    operational: tuple[str, ...] = ()
    resources: Callable[[Any], Mapping[str, float]] | None = None
    code_for: Callable[[Any], tuple[str, ...]] | None = None

    def code_modules(self, cfg: Any) -> tuple[str, ...]:
        """The cache key's code roots for ``cfg``: ``code`` plus ``code_for(cfg)``, sorted, unique."""
        extra = self.code_for(cfg) if self.code_for is not None else ()
        return tuple(sorted({*self.code, *extra}))

    def key_config(self, cfg: Any) -> dict[str, Any]:
        """The config as it enters the cache key: every field but the ``operational`` ones."""
        return {k: v for k, v in config_to_dict(cfg).items() if k not in self.operational}

    @property
    def artefact_name(self) -> str:
        return f"{self.name}.mcap"


REGISTRY: dict[str, StageSpec] = {}


def stage(
    name: str,
    *,
    config: type,
    deps: Mapping[str, str | Dep] | DepsFn | None = None,
    version: str = "1",
    code: tuple[str, ...] = (),
    libs: tuple[str, ...] = (),
    topics: Mapping[str, str] | None = None,
    description: str = "",
    external: Callable[[Any], Mapping[str, str]] | None = None,
    operational: tuple[str, ...] = (),
    resources: Callable[[Any], Mapping[str, float]] | None = None,
    code_for: Callable[[Any], tuple[str, ...]] | None = None,
) -> Callable[[Callable[[StageContext, Any], None]], Callable[[StageContext, Any], None]]:
    """Register a stage function (decorator).

    Raises:
        TypeError: ``config`` is not a frozen dataclass, or ``operational`` names a field it does not have.
    """
    if not (dataclasses.is_dataclass(config) and config.__dataclass_params__.frozen):  # type: ignore[attr-defined]
        raise TypeError(f"stage {name}: config must be a frozen dataclass")
    unknown = set(operational) - {f.name for f in dataclasses.fields(config)}
    if unknown:
        raise TypeError(f"stage {name}: operational fields {sorted(unknown)} are not fields of its config")
    if deps is None:
        deps_fn: DepsFn = lambda cfg: {}  # noqa: E731
    elif callable(deps):
        deps_fn = deps
    else:
        fixed = {k: v if isinstance(v, Dep) else Dep(v) for k, v in deps.items()}
        deps_fn = lambda cfg: fixed  # noqa: E731

    def wrap(fn: Callable[[StageContext, Any], None]) -> Callable[[StageContext, Any], None]:
        REGISTRY[name] = StageSpec(
            name=name,
            fn=fn,
            config=config,
            deps=deps_fn,
            version=version,
            code=(fn.__module__, *code),
            libs=tuple(libs),
            topics=dict(topics or {}),
            description=description or _first_line(fn.__doc__),
            external=external,
            operational=tuple(operational),
            resources=resources,
            code_for=code_for,
        )
        return fn

    return wrap


def _first_line(doc: str | None) -> str:
    lines = (doc or "").strip().splitlines()
    return lines[0] if lines else ""


PLUGIN_ENV = "GSPLATVNM_PLUGINS"


def load_stages(plugins: tuple[str, ...] = ()) -> dict[str, StageSpec]:
    """Import the built-in stages and plugin modules (``GSPLATVNM_PLUGINS``, comma separated).

    Raises:
        UsageError: a plugin module cannot be imported.
    """
    from pipeline.core.hashing import snapshot_sources

    env = tuple(p for p in os.environ.get(PLUGIN_ENV, "").split(",") if p.strip())
    # Source hashes first, before any stage imports its helpers: cache keys describe the loaded code.
    snapshot_sources(("pipeline", *sorted({m.strip().split(".")[0] for m in (*env, *plugins)})))
    importlib.import_module("pipeline.stages")
    for mod in (*env, *plugins):
        try:
            importlib.import_module(mod.strip())
        except ImportError as e:
            raise UsageError(f"plugin module {mod!r} cannot be imported: {e}") from None
    return REGISTRY


def get_stage(name: str) -> StageSpec:
    """Look up a registered stage. Raises UsageError listing the known targets."""
    if name not in REGISTRY:
        raise UsageError(f"unknown target {name!r}; known: {', '.join(sorted(REGISTRY))}")
    return REGISTRY[name]


@dataclass(frozen=True)
class Artefact:
    """A published (cached) stage output."""

    stage: str
    key: str
    dir: Path
    manifest: Mapping[str, Any]

    @property
    def mcap(self) -> Path:
        return self.dir / str(self.manifest["artefact_name"])

    @property
    def digest(self) -> str:
        return str(self.manifest["digest"])

    def open(self, expect: Mapping[str, str] | None = None) -> McapReader:
        """Open the main MCAP, validating the producing stage's declared topics (or ``expect``)."""
        topics = expect if expect is not None else self.manifest.get("topics", {})
        return McapReader(self.mcap, topics)

    def file(self, rel: str) -> Path:
        return self.dir / rel


class StageContext:
    """What a running stage sees: its config, its inputs and its (staging) output folder."""

    def __init__(
        self, spec: StageSpec, config: Any, inputs: Mapping[str, Artefact], out_dir: Path, meta: Mapping[str, Any]
    ) -> None:
        self.spec = spec
        self.config = config
        self.inputs = dict(inputs)
        self.out_dir = out_dir
        self._meta = dict(meta)
        self.timings: dict[str, float] = {}

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def key(self) -> str:
        """The cache key of the artefact being built (code, config and inputs; empty outside the runner)."""
        return str(self._meta.get("key", ""))

    def run_identity(self, ignore: tuple[str, ...] = ()) -> str:
        """sha256 of what decides this stage's result: code, inputs and the config without the ``ignore``
        fields (settings such as where a resumable state lives, which change how it runs, not what it makes)."""
        import dataclasses
        import hashlib
        import json

        cfg = {k: v for k, v in dataclasses.asdict(self.config).items() if k not in ignore}
        doc = {"stage": self.name, "config": cfg, "inputs": self._meta.get("inputs"),
               "code": self._meta.get("code_version")}
        return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()

    def input(self, name: str) -> Artefact:
        """The input artefact called ``name`` (as declared in the stage's deps)."""
        return self.inputs[name]

    def open_input(self, name: str, expect: Mapping[str, str] | None = None) -> McapReader:
        """Open an input's main MCAP, validated against the producer's declared topics (and ``expect``)."""
        art = self.inputs[name]
        topics = dict(art.manifest.get("topics", {}))
        topics.update(expect or {})
        return McapReader(art.mcap, topics)

    def path(self, rel: str) -> Path:
        """A path inside the output folder (for sidecars); parent folders are created."""
        p = self.out_dir / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def writer(self, name: str | None = None) -> McapWriter:
        """The MCAP writer of the main artefact (or of another MCAP file ``name`` in the output folder).

        The main artefact's declared topics are registered up front, so a topic that ends up with no messages
        (e.g. no episode could be planned) is still present, with its schema, for the readers' validation.
        """
        from pipeline.io.schemas import message_class

        w = McapWriter(self.path(name or self.spec.artefact_name), self._meta)
        if name is None:
            for topic, schema in sorted(self.spec.topics.items()):
                w.declare(topic, message_class(schema).DESCRIPTOR)
        return w

    def progress(self, total: int, description: str | None = None) -> AbstractContextManager[_progress.Advance]:
        return _progress.progress(total, description or self.name)

    def log(self, msg: str) -> None:
        _progress.log(f"  [{self.name}] {msg}")

    def record_timing(self, name: str, seconds: float) -> None:
        """A wall-clock measurement for the manifest (``timings.stage``); artefacts themselves stay
        deterministic, so timings never go into the MCAP."""
        self.timings[name] = round(float(seconds), 4)


def iter_specs() -> Iterator[StageSpec]:
    yield from (REGISTRY[k] for k in sorted(REGISTRY))
