"""Resolve a target and parameters into a graph of stage nodes (stage + concrete config + input nodes)."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from pipeline.config import GLOBAL_KEYS, build_config, canonical_json, config_to_dict, qualified_keys
from pipeline.core.stage import REGISTRY, StageSpec, get_stage
from pipeline.errors import UsageError


@dataclass(eq=False)
class Node:
    """One stage invocation: a stage, its concrete config and its input nodes."""

    spec: StageSpec
    config: Any
    inputs: dict[str, Node] = field(default_factory=dict)
    recipe: str = ""

    @property
    def name(self) -> str:
        return self.spec.name

    def label(self) -> str:
        return f"{self.name}[{self.recipe[:8]}]"


def _recipe(spec: StageSpec, cfg: Any, inputs: Mapping[str, Node]) -> str:
    doc = {"stage": spec.name, "config": spec.key_config(cfg), "inputs": {k: n.recipe for k, n in inputs.items()}}
    return hashlib.sha256(canonical_json(doc).encode()).hexdigest()


def resolve(target: str, params: Mapping[str, Any]) -> Node:
    """Build the node graph of ``target``.

    Args:
        target: a registered stage name.
        params: global (``key``) and qualified (``stage.key``) parameters.

    Returns:
        The root node; shared sub-graphs are the same ``Node`` object.

    Raises:
        UsageError: unknown target, a bare parameter that is not one of the global keys, or a qualified
            parameter naming an unknown stage or field (:func:`check_key`).
        ConfigError: an invalid parameter value.
    """
    memo: dict[str, Node] = {}
    used: set[str] = set()

    def visit(name: str, p: Mapping[str, Any], chain: tuple[tuple[str, str], ...]) -> Node:
        # A stage may depend on itself with another config (a DAgger round on the previous round's model);
        # a cycle is the same stage with the same config again.
        spec = get_stage(name)
        cfg, consumed = build_config(spec.config, name, p)
        here = (name, canonical_json(config_to_dict(cfg)))
        if here in chain:
            raise UsageError(f"dependency cycle: {' -> '.join([n for n, _ in chain] + [name])}")
        used.update(consumed)
        inputs = {}
        for input_name, dep in spec.deps(cfg).items():
            child = {**p, **dep.params}
            inputs[input_name] = visit(dep.stage, child, (*chain, here))
        recipe = _recipe(spec, cfg, inputs)
        if recipe not in memo:
            memo[recipe] = Node(spec=spec, config=cfg, inputs=inputs, recipe=recipe)
        return memo[recipe]

    root = visit(target, params, ())
    for key in sorted(set(params) - used):
        check_key(key)
    return root


def check_key(key: str) -> None:
    """Raise a one-line :class:`UsageError` unless ``key`` is a parameter some registered stage takes.

    A global key, a stage's qualified field (``stage.field``, ``stage.lib.field``) or an alias is fine (one that
    this target's stages do not use is ignored, so one parameter set can drive several targets).
    """
    keys = {k: p for name, spec in REGISTRY.items() for k, p in qualified_keys(name, spec.config).items()}
    aliases = {a for p in keys.values() for a in p.aliases}
    if key in GLOBAL_KEYS or key in aliases or (key in keys and not keys[key].fixed):
        return
    stage_name, dot, field_name = key.partition(".")
    if not dot:
        spellings = sorted(k for k, p in keys.items() if k.rsplit(".", 1)[-1] == key and not p.fixed)
        if spellings:
            raise UsageError(f"{key} is not a global parameter; use {' or '.join(spellings)}")
        raise UsageError(f"unknown parameter {key!r}: no stage has a field of that name")
    if stage_name not in REGISTRY:
        raise UsageError(f"parameter {key!r}: no stage named '{stage_name}'")
    if key in keys:
        raise UsageError(f"parameter {key!r}: set by the stage '{stage_name}' itself, not a parameter")
    raise UsageError(f"parameter {key!r}: stage '{stage_name}' has no field '{field_name}'"
                     f" (`pipeline params {stage_name}` lists them)")


def topo_order(root: Node) -> list[Node]:
    """Nodes in dependency order (inputs before their consumers), each once."""
    out: list[Node] = []
    seen: set[int] = set()

    def visit(n: Node) -> None:
        if id(n) in seen:
            return
        seen.add(id(n))
        for c in n.inputs.values():
            visit(c)
        out.append(n)

    visit(root)
    return out


def downstream(nodes: list[Node], of: Node) -> Iterator[Node]:
    """Nodes (from ``nodes``) that depend on ``of`` directly or transitively."""
    bad = {id(of)}
    for n in nodes:
        if any(id(c) in bad for c in n.inputs.values()):
            bad.add(id(n))
            yield n
