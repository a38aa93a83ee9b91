"""Resolve a target and parameters into a graph of stage nodes (stage + concrete config + input nodes)."""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from pipeline.config import build_config, canonical_json, config_to_dict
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
        UsageError: unknown target, a parameter that no registered stage has, or a qualified parameter
            naming an unknown stage or field. (A known parameter that this target's stages do not use is
            ignored, so one parameter set can drive several targets.)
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
    known_fields = {f.name for spec in REGISTRY.values() for f in dataclasses.fields(spec.config)}
    for key in sorted(set(params) - used):
        stage_name, dot, field_name = key.partition(".")
        if not dot:
            if key in known_fields:
                continue  # a setting of stages this target does not need (shared parameter sets)
            raise UsageError(f"unknown parameter {key!r}: no stage has a field of that name")
        if stage_name not in REGISTRY:
            raise UsageError(f"parameter {key!r}: no stage named '{stage_name}'")
        if field_name not in {f.name for f in dataclasses.fields(REGISTRY[stage_name].config)}:
            raise UsageError(f"parameter {key!r}: stage '{stage_name}' has no field '{field_name}'")
    return root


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
