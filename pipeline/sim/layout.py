"""Floor-plan math for procedural scenes: rooms -> walls with doors, furniture placement, random layouts.

All geometry is axis-aligned and in metres on the world floor (z = 0). Rooms are rectangles that share wall
centre lines; a wall is a box of thickness ``wall_thickness`` centred on the line.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Box3 = tuple[float, float, float, float, float, float]  # x0, y0, z0, x1, y1, z1

_EPS = 1e-6


@dataclass(frozen=True)
class Room:
    """A rectangular room; ``rect`` = (x0, y0, x1, y1) along the wall centre lines."""

    name: str
    rect: tuple[float, float, float, float]
    furniture: int = 3
    no_explore: bool = False

    @property
    def area(self) -> float:
        """Floor area in m^2 (wall centre lines)."""
        x0, y0, x1, y1 = self.rect
        return (x1 - x0) * (y1 - y0)


@dataclass(frozen=True)
class Door:
    """A door opening on the wall shared by two rooms.

    ``axis`` is ``"h"`` (wall along x at y = ``coord``) or ``"v"`` (wall along y at x = ``coord``);
    the opening spans ``[s0, s1]`` along the wall.
    """

    rooms: tuple[str, str]
    axis: str
    coord: float
    s0: float
    s1: float


@dataclass(frozen=True)
class Furniture:
    """A furniture item made of one or more axis-aligned boxes."""

    name: str
    room: str
    kind: str
    boxes: tuple[Box3, ...]

    @property
    def footprint(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) of the union of the boxes."""
        b = np.array(self.boxes)
        return float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 3].max()), float(b[:, 4].max())


def _edges(room: Room) -> list[tuple[str, float, float, float]]:
    x0, y0, x1, y1 = room.rect
    return [("h", y0, x0, x1), ("h", y1, x0, x1), ("v", x0, y0, y1), ("v", x1, y0, y1)]


def resolve_door(
    rooms: dict[str, Room], a: str, b: str, at: float, width: float, margin: float = 0.15
) -> Door:
    """Place a door on the wall shared by rooms ``a`` and ``b``.

    Args:
        rooms: rooms by name.
        a, b: names of the two rooms.
        at: position of the door centre as a fraction of the shared wall (0..1), clamped to fit.
        width: opening width (m).
        margin: minimum wall left on each side of the opening (m).

    Returns:
        The resolved :class:`Door`.

    Raises:
        ValueError: unknown room, or the rooms share no wall long enough for the door.
    """
    for n in (a, b):
        if n not in rooms:
            raise ValueError(f"door references unknown room {n!r}")
    for ax, c, lo, hi in _edges(rooms[a]):
        for bx, d, lo2, hi2 in _edges(rooms[b]):
            if ax != bx or abs(c - d) > _EPS:
                continue
            s_lo, s_hi = max(lo, lo2), min(hi, hi2)
            if s_hi - s_lo < width + 2 * margin - _EPS:
                continue
            centre = s_lo + at * (s_hi - s_lo)
            centre = min(max(centre, s_lo + margin + width / 2), s_hi - margin - width / 2)
            return Door((a, b), ax, c, centre - width / 2, centre + width / 2)
    raise ValueError(f"rooms {a!r} and {b!r} share no wall long enough for a {width} m door")


def _merge(intervals: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    for lo, hi in sorted(intervals):
        if out and lo <= out[-1][1] + _EPS:
            out[-1] = (out[-1][0], max(out[-1][1], hi))
        else:
            out.append((lo, hi))
    return out


def wall_boxes(
    rooms: list[Room], doors: list[Door], height: float, thickness: float, door_height: float
) -> list[tuple[Box3, str]]:
    """Wall boxes (with lintels above doors) for a set of rooms.

    Args:
        rooms: the rooms (axis-aligned rectangles sharing wall centre lines).
        doors: resolved door openings.
        height: wall height (m), equal to the ceiling height.
        thickness: wall thickness (m).
        door_height: top of the door openings (m).

    Returns:
        List of (box, role) with role ``"wall"`` or ``"lintel"``.
    """
    lines: dict[tuple[str, float], list[tuple[float, float]]] = {}
    for r in rooms:
        for ax, c, lo, hi in _edges(r):
            key = (ax, round(c, 6))
            lines.setdefault(key, []).append((lo, hi))
    half, ext = thickness / 2.0, 0.49 * thickness
    out: list[tuple[Box3, str]] = []

    def mk(ax: str, c: float, lo: float, hi: float, z0: float, z1: float) -> Box3:
        if ax == "h":
            return (lo, c - half, z0, hi, c + half, z1)
        return (c - half, lo, z0, c + half, hi, z1)

    for (ax, c), ivs in sorted(lines.items()):
        line_doors = sorted((d.s0, d.s1) for d in doors if d.axis == ax and abs(d.coord - c) < _EPS)
        for lo, hi in _merge(ivs):
            cuts = [(s0, s1) for s0, s1 in line_doors if s0 >= lo - _EPS and s1 <= hi + _EPS]
            start, start_is_door = lo, False
            for s0, s1 in cuts:
                a = start if start_is_door else start - ext
                if s0 - start > _EPS:
                    out.append((mk(ax, c, a, s0, 0.0, height), "wall"))
                out.append((mk(ax, c, s0, s1, door_height, height), "lintel"))
                start, start_is_door = s1, True
            a = start if start_is_door else start - ext
            if hi - start > _EPS:
                out.append((mk(ax, c, a, hi + ext, 0.0, height), "wall"))
    return out


def _overlap(a: tuple[float, float, float, float], b: tuple[float, float, float, float], gap: float) -> bool:
    return not (a[2] + gap <= b[0] or b[2] + gap <= a[0] or a[3] + gap <= b[1] or b[3] + gap <= a[1])


def place_furniture(
    room: Room,
    doors: list[Door],
    rng: np.random.Generator,
    wall_thickness: float,
    gap: float = 0.75,
    tries: int = 60,
) -> list[Furniture]:
    """Place ``room.furniture`` items: cabinets/shelves/sofas against walls and tables free-standing.

    Items keep ``gap`` metres from each other and from the walls (free-standing) and never block a door
    (a 1 m deep zone in front of each door of the room stays clear), so the free space stays connected.

    Args:
        room: the room.
        doors: all doors (those of this room are used).
        rng: seeded generator.
        wall_thickness: wall thickness (m).
        gap: minimum clearance between items (m); must exceed the robot diameter.
        tries: placement attempts per item.

    Returns:
        The placed items (possibly fewer than requested in a crowded room).
    """
    x0, y0, x1, y1 = room.rect
    h = wall_thickness / 2.0 + 0.01
    ix0, iy0, ix1, iy1 = x0 + h, y0 + h, x1 - h, y1 - h
    keep_out: list[tuple[float, float, float, float]] = []
    for door in doors:
        if room.name not in door.rooms:
            continue
        if door.axis == "h":
            keep_out.append((door.s0 - 0.35, door.coord - 1.0, door.s1 + 0.35, door.coord + 1.0))
        else:
            keep_out.append((door.coord - 1.0, door.s0 - 0.35, door.coord + 1.0, door.s1 + 0.35))
    placed: list[Furniture] = []
    for i in range(room.furniture):
        for _ in range(tries):
            kind = (
                "table"
                if (rng.uniform() < 0.3 and room.area > 9.0)
                else str(rng.choice(["cabinet", "shelf", "sofa", "crate"]))
            )
            if kind == "table":
                w, d = rng.uniform(0.7, 1.6), rng.uniform(0.6, 1.0)
                if rng.uniform() < 0.5:
                    w, d = d, w
                cx = rng.uniform(ix0 + gap + w / 2, max(ix0 + gap + w / 2, ix1 - gap - w / 2))
                cy = rng.uniform(iy0 + gap + d / 2, max(iy0 + gap + d / 2, iy1 - gap - d / 2))
                fp = (cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2)
                if (
                    fp[0] < ix0 + gap - _EPS
                    or fp[2] > ix1 - gap + _EPS
                    or fp[1] < iy0 + gap - _EPS
                    or fp[3] > iy1 - gap + _EPS
                ):
                    continue
                top = rng.uniform(0.68, 0.8)
                leg = 0.06
                boxes: list[Box3] = [(fp[0], fp[1], top - 0.05, fp[2], fp[3], top)]
                for lx, ly in (
                    (fp[0], fp[1]),
                    (fp[2] - leg, fp[1]),
                    (fp[0], fp[3] - leg),
                    (fp[2] - leg, fp[3] - leg),
                ):
                    boxes.append((lx, ly, 0.0, lx + leg, ly + leg, top - 0.05))
            else:
                w = rng.uniform(0.5, 1.5) if kind != "crate" else rng.uniform(0.35, 0.7)
                d = rng.uniform(0.3, 0.65) if kind != "sofa" else rng.uniform(0.7, 0.9)
                ht = {"cabinet": (0.7, 1.2), "shelf": (1.5, 2.0), "sofa": (0.45, 0.8), "crate": (0.3, 0.6)}[
                    kind
                ]
                z1 = rng.uniform(*ht)
                side = int(rng.integers(4))
                if side in (0, 1):  # against a wall along x (bottom/top)
                    if ix1 - ix0 < w:
                        continue
                    cx = rng.uniform(ix0 + w / 2, ix1 - w / 2)
                    fp = (
                        (cx - w / 2, iy0, cx + w / 2, iy0 + d)
                        if side == 0
                        else (cx - w / 2, iy1 - d, cx + w / 2, iy1)
                    )
                else:
                    if iy1 - iy0 < w:
                        continue
                    cy = rng.uniform(iy0 + w / 2, iy1 - w / 2)
                    fp = (
                        (ix0, cy - w / 2, ix0 + d, cy + w / 2)
                        if side == 2
                        else (ix1 - d, cy - w / 2, ix1, cy + w / 2)
                    )
                boxes = [(fp[0], fp[1], 0.0, fp[2], fp[3], z1)]
                if kind == "sofa":  # backrest against the wall
                    bz = z1 + rng.uniform(0.2, 0.35)
                    bd = 0.18
                    back = {
                        0: (fp[0], fp[1], fp[2], fp[1] + bd),
                        1: (fp[0], fp[3] - bd, fp[2], fp[3]),
                        2: (fp[0], fp[1], fp[0] + bd, fp[3]),
                        3: (fp[2] - bd, fp[1], fp[2], fp[3]),
                    }[side]
                    boxes.append((back[0], back[1], z1, back[2], back[3], bz))
            if any(_overlap(fp, k, 0.0) for k in keep_out):
                continue
            if any(_overlap(fp, p.footprint, gap) for p in placed):
                continue
            # Free-standing items keep ``gap`` from wall-mounted ones (checked above); wall items must leave
            # a passage from the room interior: reject if the remaining room width would fall below 2 * gap.
            if kind != "table":
                fw, fd = fp[2] - fp[0], fp[3] - fp[1]
                if (ix1 - ix0) - fw < 2 * gap and (iy1 - iy0) - fd < 2 * gap:
                    continue
            placed.append(Furniture(f"{room.name}/{kind}{i}", room.name, kind, tuple(boxes)))
            break
    return placed


def random_layout(
    rng: np.random.Generator,
    width_range: tuple[float, float],
    depth_range: tuple[float, float],
    rooms_range: tuple[int, int],
    min_side: float = 2.4,
    furniture_range: tuple[int, int] = (1, 4),
) -> tuple[list[Room], list[tuple[str, str, float]]]:
    """A random rectangular floor plan split into rooms by binary space partitioning.

    Args:
        rng: seeded generator.
        width_range, depth_range: outer size ranges (m).
        rooms_range: inclusive range of the room count.
        min_side: minimum room side (m).
        furniture_range: inclusive range of furniture items per room.

    Returns:
        (rooms, doors) with doors as (room a, room b, position fraction) along a spanning tree of the
        room adjacency graph (so every room is reachable).
    """
    W = float(rng.uniform(*width_range))
    D = float(rng.uniform(*depth_range))
    target = int(rng.integers(rooms_range[0], rooms_range[1] + 1))
    rects: list[tuple[float, float, float, float]] = [(0.0, 0.0, round(W, 2), round(D, 2))]
    for _ in range(200):
        if len(rects) >= target:
            break
        i = int(np.argmax([(r[2] - r[0]) * (r[3] - r[1]) for r in rects]))
        x0, y0, x1, y1 = rects[i]
        horiz = (x1 - x0) < (y1 - y0) if rng.uniform() < 0.8 else bool(rng.integers(2))
        lo, hi = (y0, y1) if horiz else (x0, x1)
        if hi - lo < 2 * min_side:
            horiz = not horiz
            lo, hi = (y0, y1) if horiz else (x0, x1)
            if hi - lo < 2 * min_side:
                break
        cut = round(float(rng.uniform(lo + min_side, hi - min_side)), 2)
        rects.pop(i)
        if horiz:
            rects += [(x0, y0, x1, cut), (x0, cut, x1, y1)]
        else:
            rects += [(x0, y0, cut, y1), (cut, y0, x1, y1)]
    rooms = [
        Room(f"room{i}", r, int(rng.integers(furniture_range[0], furniture_range[1] + 1)))
        for i, r in enumerate(rects)
    ]
    # Adjacency with a shared wall >= 1.3 m, then a random spanning tree (+ an occasional extra door).
    adj: list[tuple[int, int]] = []
    for i in range(len(rooms)):
        for j in range(i + 1, len(rooms)):
            for ax, c, lo, hi in _edges(rooms[i]):
                if any(
                    ax == bx and abs(c - d) < _EPS and min(hi, hi2) - max(lo, lo2) >= 1.3
                    for bx, d, lo2, hi2 in _edges(rooms[j])
                ):
                    adj.append((i, j))
                    break
    order = rng.permutation(len(adj)) if adj else np.zeros(0, dtype=np.int64)
    parent = list(range(len(rooms)))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    doors: list[tuple[str, str, float]] = []
    for k in order:
        i, j = adj[int(k)]
        if find(i) != find(j) or rng.uniform() < 0.15:
            parent[find(i)] = find(j)
            doors.append((rooms[i].name, rooms[j].name, float(rng.uniform(0.2, 0.8))))
    return rooms, doors


def _split(rng: np.random.Generator, lo: float, hi: float, n: int, min_side: float) -> list[float]:
    """``n - 1`` sorted cut positions splitting ``[lo, hi]`` into ``n`` pieces of at least ``min_side``."""
    slack = (hi - lo) - n * min_side
    w = rng.dirichlet(np.ones(n)) * slack + min_side
    return [round(float(lo + c), 2) for c in np.cumsum(w)[:-1]]


def corridor_layout(
    rng: np.random.Generator,
    width_range: tuple[float, float],
    depth_range: tuple[float, float],
    corridor_range: tuple[float, float] = (1.4, 2.0),
    side_range: tuple[float, float] = (2.4, 5.0),
    furniture_range: tuple[int, int] = (1, 4),
) -> tuple[list[Room], list[tuple[str, str, float]]]:
    """A random floor plan of rooms on both sides of a corridor that runs the floor's length (like ``medium``).

    The corridor (room ``corridor``, ``corridor_range`` m wide, 0-1 furniture items) splits the floor along x;
    each side is cut across into rooms at least ``side_range[0]`` long, as many as make the mean length along the
    corridor at most ``side_range[1]`` (single rooms can be longer). Every room has a door to the corridor, and a
    neighbour on the same side gets an extra door now and then.

    Args:
        rng: seeded generator.
        width_range, depth_range: outer size ranges (m); depth is clamped up to fit two rooms and the corridor.
        corridor_range: corridor width range (m).
        side_range: minimum room side (m, both ways) and the largest mean room length along the corridor (m).
        furniture_range: inclusive range of furniture items per room (the corridor's: 0-1).

    Returns:
        (rooms, doors) as :func:`random_layout`'s.
    """
    lo_side, hi_side = side_range
    W = round(float(rng.uniform(*width_range)), 2)
    # in whole centimetres, so that both sides keep lo_side exactly
    lo, c = round(lo_side * 100), round(float(rng.uniform(*corridor_range)) * 100)
    d_cm = max(round(float(rng.uniform(*depth_range)) * 100), 2 * lo + c)
    y0c = int(rng.integers(lo, d_cm - lo - c + 1))
    y0, y1, D = y0c / 100, (y0c + c) / 100, d_cm / 100
    rooms = [Room("corridor", (0.0, y0, W, y1), int(rng.integers(0, 2)))]
    doors: list[tuple[str, str, float]] = []
    n_lo, n_hi = max(1, int(np.ceil(W / hi_side))), max(1, int(W // lo_side))
    for side, (a, b) in (("s", (0.0, y0)), ("n", (y1, D))):
        n = int(rng.integers(min(n_lo, n_hi), n_hi + 1))
        xs = [0.0, *_split(rng, 0.0, W, n, lo_side), W]
        names = [f"{side}{i}" for i in range(n)]
        for i, name in enumerate(names):
            rooms.append(Room(name, (xs[i], a, xs[i + 1], b),
                              int(rng.integers(furniture_range[0], furniture_range[1] + 1))))
            doors.append(("corridor", name, float(rng.uniform(0.2, 0.8))))
        for p, q in zip(names, names[1:], strict=False):
            if rng.uniform() < 0.15:
                doors.append((p, q, float(rng.uniform(0.2, 0.8))))
    return rooms, doors
