"""Collision- and loss-aware A* over (x, y) on a clearance map, then yaw assignment and resampling.

Moves are 8-connected; diagonal moves may not cut the corner of an occupied cell. The cost of a move into
cell ``c`` is

    step_length * (1 + proximity_weight * prox(c) + loss_weight * loss(c)),
    prox(c) = max(0, 1 - (clearance(c) - robot_radius) / proximity_margin),

so occupied cells are impassable (collision), cells near obstacles are penalised (proximity), and an optional
per-cell loss map (e.g. a rendering-quality or perceptual loss, GSplatVNM's "loss-aware" cost) adds to it. The
octile/Euclidean heuristic times 1 is admissible because every multiplier is >= 1.

After the search the cell path is mapped to cell centres, the exact start and goal positions are put at the
ends,
the polyline is resampled at ``spacing`` by arc length (samples lie on the polyline, so they stay in free
cells), and
``yaw_i = atan2(y_{i+1} - y_i, x_{i+1} - x_i)`` (GSplatVNM eq. 3); the last pose takes the goal yaw when
given.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.nav.clearance import ClearanceMap
from pipeline.nav.errors import BlockedEndpointError, NavInputError, NoPathError

F64 = NDArray[np.float64]
I64 = NDArray[np.intp]

_SQRT2 = math.sqrt(2.0)
_MOVES = (
    (-1, -1, _SQRT2),
    (-1, 0, 1.0),
    (-1, 1, _SQRT2),
    (0, -1, 1.0),
    (0, 1, 1.0),
    (1, -1, _SQRT2),
    (1, 0, 1.0),
    (1, 1, _SQRT2),
)


@dataclass(frozen=True)
class PlannerConfig:
    """A* cost and output sampling.

    Attributes:
        proximity_weight: weight of the proximity term (0 disables it).
        proximity_margin: clearance beyond the robot radius at which the proximity cost vanishes (> 0).
        loss_weight: weight of the optional per-cell loss map.
        spacing: arc-length spacing of the output poses (0.25 m ~ the VNM's waypoint spacing).
        snap_radius: occupied start/goal cells are moved to the nearest free cell within this distance
            (0 = never snap; raise instead).
    """

    proximity_weight: float = 2.0
    proximity_margin: float = 0.5
    loss_weight: float = 0.0
    spacing: float = 0.25
    snap_radius: float = 0.0

    def __post_init__(self) -> None:
        for name in ("proximity_weight", "loss_weight", "snap_radius"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise NavInputError(f"{name} must be finite and >= 0, got {v}")
        for name in ("proximity_margin", "spacing"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise NavInputError(f"{name} must be finite and > 0, got {v}")


@dataclass(frozen=True)
class Plan:
    """A planned trajectory.

    Attributes:
        poses: (M, 3) ``(x, y, yaw)`` from start to goal at ``spacing`` (first = start position, last = goal).
        cells: (K, 2) ``(iy, ix)`` cells visited by A*.
        length: polyline length of the path.
        cost: A* cost of the path.
    """

    poses: F64
    cells: I64
    length: float
    cost: float


def plan_path(
    cmap: ClearanceMap,
    start: tuple[float, float] | tuple[float, float, float],
    goal: tuple[float, float] | tuple[float, float, float],
    cfg: PlannerConfig | None = None,
    loss_map: F64 | None = None,
) -> Plan:
    """Plan a collision-free path from ``start`` to ``goal`` on ``cmap``.

    Args:
        cmap: clearance map (occupancy, clearance).
        start: ``(x, y)`` or ``(x, y, yaw)``; a yaw replaces the first pose's yaw.
        goal: ``(x, y)`` or ``(x, y, yaw)``; a yaw becomes the last pose's yaw.
        cfg: planner settings (default :class:`PlannerConfig`).
        loss_map: optional (ny, nx) non-negative per-cell loss.

    Returns:
        The plan.

    Raises:
        BlockedEndpointError: start/goal outside the grid or occupied (and not snappable).
        NoPathError: no collision-free path exists.
        NavInputError: bad loss map.
    """
    cfg = cfg or PlannerConfig()
    grid = cmap.grid
    if loss_map is not None:
        loss_map = np.asarray(loss_map, dtype=np.float64)
        if loss_map.shape != (grid.ny, grid.nx) or not np.all(np.isfinite(loss_map)) or np.any(loss_map < 0):
            raise NavInputError(
                f"loss_map: need finite, >= 0, shape {(grid.ny, grid.nx)}; got {loss_map.shape}"
            )
    s_cell, s_snapped = _endpoint_cell(cmap, start, "start", cfg.snap_radius)
    g_cell, g_snapped = _endpoint_cell(cmap, goal, "goal", cfg.snap_radius)
    mult = np.asarray(proximity_cost(np.minimum(cmap.clearance, 1e300) - cmap.robot_radius, cfg.proximity_margin,
                                     cfg.proximity_weight), dtype=np.float64)
    if loss_map is not None:
        mult = mult + cfg.loss_weight * loss_map
    cells, cost = _astar(cmap.occupied, mult, s_cell, g_cell)
    if cells is None:
        raise NoPathError(
            f"no collision-free path from start ({start[0]:.3f}, {start[1]:.3f}) "
            f"to goal ({goal[0]:.3f}, {goal[1]:.3f})"
        )
    centres = [grid.cell_to_world(int(iy), int(ix)) for iy, ix in cells]
    head = [centres[0]] if s_snapped else [(float(start[0]), float(start[1]))]
    tail = [centres[-1]] if g_snapped else [(float(goal[0]), float(goal[1]))]
    xy = np.array(head + centres[1:-1] + tail, dtype=np.float64)
    poses = resample_path(xy, cfg.spacing)
    if len(start) == 3:
        poses[0, 2] = float(start[2])  # type: ignore[misc]
    if len(goal) == 3:
        poses[-1, 2] = float(goal[2])  # type: ignore[misc]
    seg = np.diff(xy, axis=0)
    length = float(np.linalg.norm(seg, axis=1).sum())
    return Plan(poses, np.asarray(cells, dtype=np.intp), length, cost * grid.resolution)


def proximity_cost(excess: NDArray[np.floating[Any]], margin: float, weight: float) -> NDArray[np.floating[Any]]:
    """The move-cost multiplier of the proximity term, ``1 + weight * max(0, 1 - excess / margin)``, of cells
    whose clearance beyond the robot radius is ``excess`` (any shape; 1 from ``margin`` on)."""
    return 1.0 + weight * np.clip(1.0 - excess / margin, 0.0, 1.0)


def resample_path(xy: F64, spacing: float) -> F64:
    """Resample a polyline by arc length and assign yaw = atan2 of consecutive points.

    Args:
        xy: (K, 2) polyline vertices (K >= 1).
        spacing: arc-length step (> 0); the last sample is the polyline end.

    Returns:
        (M, 3) poses ``(x, y, yaw)``; the last pose repeats the previous yaw (a single point gets yaw 0).
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 1:
        raise NavInputError(f"xy: expected (K, 2) with K >= 1, got {xy.shape}")
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-12])
    xy = xy[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    total = float(s[-1])
    if total <= 0.0:
        return np.array([[xy[0, 0], xy[0, 1], 0.0]])
    n = max(1, math.ceil(total / spacing - 1e-9))
    t = np.linspace(0.0, total, n + 1)
    pts = np.column_stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])])
    d = np.diff(pts, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    yaw = np.concatenate([yaw, yaw[-1:]])
    return np.column_stack([pts, yaw])


def facing_turn(start: tuple[float, float, float], toward: tuple[float, float]) -> float:
    """The in-place turn (rad, left positive, the shorter way round, in [-pi, pi]) that makes a robot at ``start``
    (x, y, yaw) face the point ``toward`` (x, y)."""
    bearing = math.atan2(float(toward[1]) - float(start[1]), float(toward[0]) - float(start[0]))
    return math.remainder(bearing - float(start[2]), 2.0 * math.pi)


def aim_point(start: tuple[float, float, float], points: F64, ahead_m: float) -> tuple[float, float]:
    """The point a robot at ``start`` turns to face before following ``points``: the first one at least ``ahead_m``
    from its position (the first one when ``ahead_m`` <= 0), or the last one when none is that far.

    Args:
        start: (x, y, yaw) start pose.
        points: (K, >= 2) path points in order, K >= 1 (x, y first).
        ahead_m: the least distance of the faced point (m).
    """
    p = np.asarray(points, dtype=np.float64)
    far = np.flatnonzero(np.hypot(p[:, 0] - float(start[0]), p[:, 1] - float(start[1])) >= ahead_m)
    q = p[far[0]] if len(far) else p[-1]
    return float(q[0]), float(q[1])


def turn_poses(start: tuple[float, float, float], toward: tuple[float, float], step_deg: float) -> F64:
    """Poses at the start position that turn the robot from its heading to the bearing of ``toward``.

    A target sequence that begins behind the robot shows it nothing it can recognise; these views, rendered at
    the start position, lead it round first.

    Args:
        start: (x, y, yaw) start pose.
        toward: (x, y) the point to face (the first target along the path).
        step_deg: the largest turn between consecutive poses (degrees); <= 0: no poses.

    Returns:
        (n, 3) poses ``(x, y, yaw)``, the start heading excluded and the last facing ``toward``, evenly spaced by
        the shorter way round; empty (0, 3) when the turn is at most ``step_deg``.
    """
    x, y, yaw = (float(v) for v in start)
    turn = facing_turn(start, toward)
    if step_deg <= 0.0 or abs(math.degrees(turn)) <= step_deg:
        return np.zeros((0, 3))
    n = math.ceil(abs(math.degrees(turn)) / step_deg - 1e-9)
    yaws = [math.remainder(yaw + turn * k / n, 2.0 * math.pi) for k in range(1, n + 1)]
    return np.array([[x, y, a] for a in yaws], dtype=np.float64)


def corner_poses(poses: F64, step_deg: float) -> F64:
    """Insert views where consecutive poses turn by more than ``step_deg``, so that no two consecutive views of the
    sequence differ by more than that in heading.

    A path resampled by arc length turns a corner between two of its samples: at a door off a corridor the view
    before faces down the corridor and the one after faces into the room, 60-90 degrees apart, and the two share
    little of what they see. Between such a pair this inserts ``ceil(|turn| / step_deg) - 1`` poses whose position
    and heading are interpolated evenly from the first to the second (the heading the shorter way round), as a
    robot driving an arc round the corner would see them.

    Args:
        poses: (M, 3) ``(x, y, yaw)`` in order.
        step_deg: the largest heading change between consecutive output poses (degrees); <= 0: ``poses`` unchanged.

    Returns:
        (M', 3) poses, M' >= M: every input pose, in order, with the inserted ones between.
    """
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    if step_deg <= 0.0 or len(p) < 2:
        return p.copy()
    out = [p[0]]
    for a, b in zip(p[:-1], p[1:], strict=True):
        turn = math.remainder(float(b[2] - a[2]), 2.0 * math.pi)
        n = math.ceil(abs(math.degrees(turn)) / step_deg - 1e-9)
        for k in range(1, n):
            f = k / n
            out.append(np.array([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]),
                                 math.remainder(float(a[2]) + f * turn, 2.0 * math.pi)]))
        out.append(b)
    return np.array(out, dtype=np.float64)


# ---------------------------------------------------------------------- internals
def _endpoint_cell(
    cmap: ClearanceMap, p: tuple[float, ...], name: str, snap_radius: float
) -> tuple[tuple[int, int], bool]:
    """Cell of an endpoint and whether it was snapped to another (free) cell."""
    grid = cmap.grid
    if len(p) not in (2, 3) or not all(math.isfinite(float(v)) for v in p):
        raise NavInputError(f"{name}: expected finite (x, y) or (x, y, yaw), got {p}")
    cell = grid.world_to_cell(float(p[0]), float(p[1]))
    if not grid.contains(*cell):
        raise BlockedEndpointError(f"{name} ({p[0]:.3f}, {p[1]:.3f}) lies outside the planning grid")
    if not cmap.occupied[cell]:
        return cell, False
    if snap_radius > 0:
        free = np.argwhere(~cmap.occupied)
        if free.size:
            d = np.hypot(free[:, 0] - cell[0], free[:, 1] - cell[1]) * grid.resolution
            j = int(np.argmin(d))
            if d[j] <= snap_radius:
                return (int(free[j, 0]), int(free[j, 1])), True
    raise BlockedEndpointError(
        f"{name} ({p[0]:.3f}, {p[1]:.3f}) is in an occupied cell (clearance {cmap.clearance[cell]:.3f} "
        f"<= robot radius {cmap.robot_radius:.3f}) and no free cell is within snap_radius {snap_radius}"
    )


def _astar(
    occupied: NDArray[np.bool_], mult: F64, start: tuple[int, int], goal: tuple[int, int]
) -> tuple[list[tuple[int, int]] | None, float]:
    ny, nx = occupied.shape
    free = ~occupied
    g = np.full(ny * nx, np.inf)
    parent = np.full(ny * nx, -1, dtype=np.int64)
    closed = np.zeros(ny * nx, dtype=bool)
    gy, gx = goal
    s = start[0] * nx + start[1]
    goal_i = gy * nx + gx
    g[s] = 0.0
    heap: list[tuple[float, float, int]] = [(0.0, 0.0, s)]
    multf = mult.ravel()
    while heap:
        _, gc, cur = heapq.heappop(heap)
        if closed[cur]:
            continue
        closed[cur] = True
        if cur == goal_i:
            break
        cy, cx = divmod(cur, nx)
        for dy, dx, step in _MOVES:
            yy, xx = cy + dy, cx + dx
            if yy < 0 or yy >= ny or xx < 0 or xx >= nx or not free[yy, xx]:
                continue
            if dy and dx and not (free[cy, xx] and free[yy, cx]):
                continue  # no corner cutting
            nb = yy * nx + xx
            if closed[nb]:
                continue
            ng = gc + step * multf[nb]
            if ng < g[nb]:
                g[nb] = ng
                parent[nb] = cur
                h = math.hypot(yy - gy, xx - gx)
                heapq.heappush(heap, (ng + h, ng, nb))
    if not closed[goal_i]:
        return None, math.inf
    path = [goal_i]
    while path[-1] != s:
        path.append(int(parent[path[-1]]))
    path.reverse()
    return [divmod(i, nx) for i in path], float(g[goal_i])
