"""Scene definitions: the TOML files in ``datasets/scenes`` and the generated families ``train-<k>`` / ``val-<k>``.

``datasets/scenes/<env>.toml`` lists the rooms (rectangles), the doors between them and the build parameters of
one evaluation env; the families ``train-<k>`` (training) and ``val-<k>`` (validation: the same generator,
disjoint seeds) are drawn from ``datasets/scenes/train.toml`` by :func:`pipeline.sim.layout.random_layout`.
A ``[variants.<name>]`` table of that file defines ``train-<name>-<k>`` / ``val-<name>-<k>``: the same generator
with its own size ranges and seed bases (every family's seed range is checked disjoint from the others'), or,
with ``layout = "corridor"``, rooms on both sides of a corridor (:func:`pipeline.sim.layout.corridor_layout`).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.sim.errors import SceneDefinitionError
from pipeline.sim.layout import Room, corridor_layout, random_layout

DEFAULT_DEFINITIONS_DIR = Path(__file__).resolve().parents[3] / "datasets" / "scenes"
# Generated scene families (``<family>-<k>``): train for training, val for choosing defaults and recipes.
GENERATED_FAMILIES = ("train", "val")


@dataclass(frozen=True)
class SceneDefinition:
    """A parsed scene definition (one TOML file or one member of the training family)."""

    name: str
    seed: int
    rooms: tuple[Room, ...]
    doors: tuple[tuple[str, str, float, float], ...]  # (room a, room b, at, width)
    wall_height: float = 2.5
    wall_thickness: float = 0.12
    door_height: float = 2.05
    texel_m: float = 0.02
    source: str = ""


def generated_family(env: str) -> str | None:
    """The generated family an env name belongs to.

    Args:
        env: env name.

    Returns:
        ``train`` or ``val`` for ``train-<...>`` / ``val-<...>``, else None.
    """
    return next((f for f in GENERATED_FAMILIES if env.startswith(f + "-")), None)


def _req(d: dict[str, Any], key: str, typ: type | tuple[type, ...], where: str) -> Any:
    if key not in d:
        raise SceneDefinitionError(f"{where}: missing field {key!r}")
    v = d[key]
    if not isinstance(v, typ) or isinstance(v, bool) and typ is not bool:
        raise SceneDefinitionError(f"{where}: field {key!r} has type {type(v).__name__}")
    return v


def load_definition(env: str, definitions_dir: Path | None = None) -> SceneDefinition:
    """Parse the definition of a procedural env.

    Args:
        env: ``tiny``, ``small``, ``medium``, ``large`` (any ``<env>.toml``) or ``train-<k>``.
        definitions_dir: folder of the TOML files (default ``datasets/scenes``).

    Returns:
        The definition.

    Raises:
        SceneDefinitionError: unknown env, unreadable TOML or an invalid field (named in the message).
    """
    ddir = definitions_dir or DEFAULT_DEFINITIONS_DIR
    family = generated_family(env)
    if family is not None:
        rest = env[len(family) + 1 :]
        variant, _, k_str = rest.rpartition("-")
        if not k_str.isdigit():
            raise SceneDefinitionError(f"env {env!r}: {family} scenes are named {family}-<k> or "
                                       f"{family}-<variant>-<k> with k = 0, 1, ...")
        return _train_definition(int(k_str), ddir / "train.toml", family, variant)
    path = ddir / f"{env}.toml"
    if not path.is_file():
        avail = sorted(p.stem for p in ddir.glob("*.toml") if p.stem != "train")
        raise SceneDefinitionError(
            f"unknown env {env!r} (no {path}); known: {avail} or train-<k>, val-<k> or a mesh path"
        )
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise SceneDefinitionError(f"{path}: {e}") from e
    rooms = []
    for i, r in enumerate(_req(doc, "rooms", list, str(path))):
        where = f"{path}: rooms[{i}]"
        rect = _req(r, "rect", list, where)
        if (
            len(rect) != 4
            or not all(isinstance(v, (int, float)) for v in rect)
            or rect[2] <= rect[0]
            or rect[3] <= rect[1]
        ):
            raise SceneDefinitionError(
                f"{where}: field 'rect' must be [x0, y0, x1, y1] with x1 > x0, y1 > y0"
            )
        rooms.append(
            Room(
                _req(r, "name", str, where),
                tuple(float(v) for v in rect),  # type: ignore[arg-type]
                int(r.get("furniture", 3)),
                bool(r.get("no_explore", False)),
            )
        )
    if len({r.name for r in rooms}) != len(rooms):
        raise SceneDefinitionError(f"{path}: field 'rooms' has duplicate names")
    doors = []
    for i, dd in enumerate(doc.get("doors", [])):
        where = f"{path}: doors[{i}]"
        pair = _req(dd, "rooms", list, where)
        if len(pair) != 2:
            raise SceneDefinitionError(f"{where}: field 'rooms' must name two rooms")
        doors.append((str(pair[0]), str(pair[1]), float(dd.get("at", 0.5)), float(dd.get("width", 0.9))))
    return SceneDefinition(
        name=str(doc.get("name", env)),
        seed=int(_req(doc, "seed", int, str(path))),
        rooms=tuple(rooms),
        doors=tuple(doors),
        wall_height=float(doc.get("wall_height", 2.5)),
        wall_thickness=float(doc.get("wall_thickness", 0.12)),
        door_height=float(doc.get("door_height", 2.05)),
        texel_m=float(doc.get("texel_m", 0.02)),
        source=str(path.name),
    )


def _family_table(doc: dict[str, Any], variant: str, path: Path) -> dict[str, Any]:
    """The generator fields of ``variant`` ("" for the base families): the file's top level, overridden by its
    ``[variants.<variant>]`` table.

    Raises:
        SceneDefinitionError: unknown variant, or two families whose seed ranges overlap.
    """
    variants = doc.get("variants", {})
    if not isinstance(variants, dict):
        raise SceneDefinitionError(f"{path}: field 'variants' must be a table of tables")
    if variant and variant not in variants:
        raise SceneDefinitionError(f"{path}: no variant {variant!r} (known: {', '.join(sorted(variants)) or 'none'})")
    span = int(doc.get("family_span", 10_000))
    bases: list[tuple[int, str]] = []
    for name, table in [("", doc)] + sorted(variants.items()):
        for family in GENERATED_FAMILIES:
            key = "seed_base" if family == "train" else f"{family}_seed_base"
            if key in table:
                bases.append((int(table[key]), f"{family}-{name}-<k>" if name else f"{family}-<k>"))
    bases.sort()
    for (a, na), (b, nb) in zip(bases, bases[1:], strict=False):
        if b < a + span:
            raise SceneDefinitionError(f"{path}: the seeds of {na} ({a}..{a + span - 1}) and {nb} ({b}..) overlap "
                                       f"(family_span {span})")
    return {k: v for k, v in doc.items() if k != "variants"} | (variants[variant] if variant else {})


def _train_definition(k: int, path: Path, family: str = "train", variant: str = "") -> SceneDefinition:
    """Member ``k`` of a generated family: ``train`` (seed ``seed_base + k``) or ``val`` (``val_seed_base + k``),
    of the base generator or of one of its variants."""
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise SceneDefinitionError(f"{path}: {e}") from e
    where = f"{path}: variants.{variant}" if variant else str(path)
    doc = _family_table(doc, variant, path)
    base_key = "seed_base" if family == "train" else f"{family}_seed_base"
    base = int(_req(doc, base_key, int, where))
    span = int(doc.get("family_span", 10_000))
    name = f"{family}-{variant}-{k}" if variant else f"{family}-{k}"
    if k >= span:
        raise SceneDefinitionError(f"env {name}: k must be < {span} ({path}: family_span), "
                                   "so that the families' seeds stay disjoint")
    seed = base + k
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x1A40]))
    layout = doc.get("layout", "bsp")
    size = (tuple(_req(doc, "width_range", list, where)), tuple(_req(doc, "depth_range", list, where)))
    furniture = tuple(doc.get("furniture_range", [1, 4]))
    if layout == "bsp":
        rooms, doors = random_layout(rng, *size, tuple(_req(doc, "rooms_range", list, where)),  # type: ignore[arg-type]
                                     furniture_range=furniture)
    elif layout == "corridor":
        rooms, doors = corridor_layout(rng, *size, corridor_range=tuple(_req(doc, "corridor_range", list, where)),
                                       side_range=tuple(doc.get("side_range", [2.4, 5.0])),
                                       furniture_range=furniture)  # type: ignore[arg-type]
    else:
        raise SceneDefinitionError(f"{where}: field 'layout' must be 'bsp' or 'corridor', got {layout!r}")
    member = f"{variant}-{k}" if variant else str(k)
    return SceneDefinition(
        name=name,
        seed=seed,
        rooms=tuple(rooms),
        doors=tuple((a, b, at, 0.9) for a, b, at in doors),
        wall_height=float(doc.get("wall_height", 2.5)),
        texel_m=float(doc.get("texel_m", 0.02)),
        source=f"{path.name}#{family}-{member}" if family != "train" else f"{path.name}#{member}",
    )
