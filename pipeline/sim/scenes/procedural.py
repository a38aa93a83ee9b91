"""The procedural builder: a scene definition becomes rooms, doors, furniture and walls as one textured mesh.

Furniture is placed per room (seeded), then dropped, last placed first, until the robot's free space is one
connected region; the geometry is built by :class:`pipeline.sim.meshbuild.MeshBuilder`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.sim.errors import SceneDefinitionError
from pipeline.sim.layout import Door, Furniture, place_furniture, resolve_door, wall_boxes
from pipeline.sim.meshbuild import MeshBuilder
from pipeline.sim.scenes.model import Scene
from pipeline.sim.scenes.spec import SceneDefinition, generated_family, load_definition


def build_procedural_scene(env: str, seed: int | None = None, definitions_dir: Path | None = None) -> Scene:
    """Build the scene of a procedural env.

    Args:
        env: ``tiny|small|medium|large`` (any ``<env>.toml``) or ``train-<k>`` / ``val-<k>``.
        seed: overrides the definition's seed (furniture and textures change, the room layout does not,
            except for ``train-<k>`` whose layout also derives from its seed base).
        definitions_dir: folder of the TOML definitions (default ``datasets/scenes``).

    Returns:
        The scene; the same (env, seed) always gives identical arrays.

    Raises:
        SceneDefinitionError: unknown env or invalid definition.
    """
    d = load_definition(env, definitions_dir)
    s = d.seed if seed is None else int(seed)
    rooms = {r.name: r for r in d.rooms}
    try:
        doors = [resolve_door(rooms, a, b, at, w) for a, b, at, w in d.doors]
    except ValueError as e:
        raise SceneDefinitionError(f"{d.source}: doors: {e}") from e
    rng = np.random.default_rng(np.random.SeedSequence([s, 0xF0]))
    furniture: list[Furniture] = []
    for r in d.rooms:
        furniture += place_furniture(r, doors, rng, d.wall_thickness)
    furniture = _ensure_connected(d, doors, furniture)

    mb = _geometry_builder(d, doors, furniture)
    tm = mb.build(s)
    info: dict[str, Any] = {
        "seed": s,
        "source": f"procedural:{d.source}",
        "family": generated_family(env) or "eval",
        "area_m2": round(sum(r.area for r in d.rooms), 4),
        "wall_height": d.wall_height,
        "wall_thickness": d.wall_thickness,
        "door_height": d.door_height,
        "texel_m": d.texel_m,
        "rooms": [
            {
                "name": r.name,
                "polygon": _rect_poly(r.rect),
                "area_m2": round(r.area, 4),
                "no_explore": r.no_explore,
            }
            for r in d.rooms
        ],
        "doors": [
            {
                "rooms": list(dr.rooms),
                "axis": dr.axis,
                "coord": dr.coord,
                "span": [round(dr.s0, 6), round(dr.s1, 6)],
            }
            for dr in doors
        ],
        "furniture": [
            {"name": f.name, "room": f.room, "kind": f.kind, "boxes": [list(b) for b in f.boxes]}
            for f in furniture
        ],
        "no_explore": [{"name": r.name, "polygon": _rect_poly(r.rect)} for r in d.rooms if r.no_explore],
    }
    return Scene(
        d.name, tm.vertices, tm.triangles, tm.tri_uv, tm.tri_chart, tm.charts, tm.atlas, None, False, info
    )



def _rect_poly(r: tuple[float, float, float, float]) -> list[list[float]]:
    x0, y0, x1, y1 = r
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def _geometry_builder(d: SceneDefinition, doors: list[Door], furniture: list[Furniture]) -> MeshBuilder:
    mb = MeshBuilder(d.texel_m)
    h = d.wall_thickness / 2.0
    # Floors and ceilings cover the room interiors only (so the inside of a wall has no floor: never free);
    # door openings get a threshold floor strip.
    for r in d.rooms:
        x0, y0, x1, y1 = r.rect[0] + h, r.rect[1] + h, r.rect[2] - h, r.rect[3] - h
        mb.add_quad((x0, y0, 0.0), (x1 - x0, 0, 0), (0, y1 - y0, 0), "floor")
        mb.add_quad((x0, y1, d.wall_height), (x1 - x0, 0, 0), (0, y0 - y1, 0), "ceiling")
    for dr in doors:
        if dr.axis == "h":
            mb.add_quad((dr.s0, dr.coord - h, 0.0), (dr.s1 - dr.s0, 0, 0), (0, 2 * h, 0), "floor")
        else:
            mb.add_quad((dr.coord - h, dr.s0, 0.0), (2 * h, 0, 0), (0, dr.s1 - dr.s0, 0), "floor")
    for box, _role in wall_boxes(list(d.rooms), doors, d.wall_height, d.wall_thickness, d.door_height):
        mb.add_box(box, "wall", bottom=box[2] > 0.0, top=True)
    for f in furniture:
        for b in f.boxes:
            mb.add_box(b, "furniture", bottom=b[2] > 0.0)
    return mb


def _ensure_connected(
    d: SceneDefinition, doors: list[Door], furniture: list[Furniture], robot_radius: float = 0.2
) -> list[Furniture]:
    """Drop furniture (last placed first) until the free space of every room is one connected region."""
    from pipeline.sim.occupancy import OccupancyGrid

    items = list(furniture)
    for _ in range(len(furniture) + 1):
        verts, tris = _geometry_builder(d, doors, items).geometry()
        grid = OccupancyGrid.from_mesh(
            verts, tris, robot_radius=robot_radius, resolution=0.05, solid_backfaces=True
        )
        labels = grid.labels
        seen: set[int] = set()
        bad_room = None
        for r in d.rooms:
            x0, y0, x1, y1 = r.rect
            ii, jj = grid.cells_in_rect(x0, y0, x1, y1)
            lab = labels[ii, jj]
            lab = lab[lab > 0]
            if lab.size == 0:
                bad_room = r.name
                break
            seen |= set(np.unique(lab).tolist())
        if bad_room is None and len(seen) == 1:
            return items
        victims = [i for i, f in enumerate(items) if bad_room is None or f.room == bad_room]
        if not victims:
            if bad_room is not None:
                raise SceneDefinitionError(f"{d.source}: room {bad_room!r} has no free space for the robot")
            raise SceneDefinitionError(
                f"{d.source}: rooms are not connected by doors wide enough for the robot"
            )
        items.pop(victims[-1])
    return items
