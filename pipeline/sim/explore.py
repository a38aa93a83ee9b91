"""Frontier-based exploration from the robot's own depth images (not omniscient).

The robot builds a 2D map (unknown / free / occupied) from its depth images and ground-truth pose (a perfect
SLAM is assumed), plans with Dijkstra to the nearest frontier (known free cell next to unknown space, outside
the scene's ``no_explore`` regions) and follows the path with a pure-pursuit controller within the robot's
limits. When no reachable frontier is left, it keeps collecting views by driving to random known-free places.
One frame is emitted per robot step (``dt`` = 0.5 s) until exactly ``db_size`` frames.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from pipeline.geometry import wrap_angle
from pipeline.sim.errors import ConfigError
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.pathfind import backtrack, dijkstra
from pipeline.sim.polygons import rasterize_polygons
from pipeline.sim.render import Renderer
from pipeline.sim.robot import RobotConfig, RobotSim
from pipeline.sim.scenes import Scene

F64 = NDArray[np.float64]
UNKNOWN, FREE, OCC = 0, 1, 2


@dataclass(frozen=True)
class ExploreConfig:
    """Exploration settings.

    Attributes:
        db_size: number of frames to record (one per robot step).
        seed: seed of the start pose, the odometry noise and the revisit targets.
        start: optional start pose (x, y, yaw); default: random free pose outside no_explore regions.
        max_range: depth used for mapping up to this horizontal range (m).
        col_stride, row_stride: pixel subsampling of the depth image for mapping.
        replan_every: steps between re-plans.
        goal_tolerance: a target counts as reached within this distance (m).
        lookahead: pure-pursuit lookahead (m).
        min_frontier_cells: smallest frontier cluster considered.
        wall_cost: extra planning cost near obstacles (keeps paths centred).
        stuck_steps: steps without progress before a target is abandoned.
        revisit_min_dist: minimum distance of a revisit target (m).
        initial_spin: drive one small circle at the start to see around (an arc, not an in-place turn,
            so that consecutive images have a baseline for SfM).
        spin_speed: forward speed during the initial circle (m/s).
    """

    db_size: int = 300
    seed: int = 0
    start: tuple[float, float, float] | None = None
    max_range: float = 4.0
    col_stride: int = 4
    row_stride: int = 2
    replan_every: int = 4
    goal_tolerance: float = 0.3
    lookahead: float = 0.45
    min_frontier_cells: int = 6
    wall_cost: float = 3.0
    stuck_steps: int = 8
    revisit_min_dist: float = 1.5
    initial_spin: bool = True
    spin_speed: float = 0.1

    def __post_init__(self) -> None:
        if self.db_size < 1:
            raise ConfigError(f"ExploreConfig.db_size must be >= 1, got {self.db_size}")
        if self.max_range <= 0 or self.col_stride < 1 or self.row_stride < 1 or self.replan_every < 1:
            raise ConfigError("ExploreConfig.max_range/col_stride/row_stride/replan_every must be positive")


@dataclass(frozen=True)
class ExploreFrame:
    """One recorded frame.

    Attributes:
        index: frame number (0-based).
        t: time (s) = index * dt.
        rgb: (H, W, 3) uint8 image.
        depth: (H, W) float32 z-depth (m), inf where nothing is hit.
        T_world_cam: (4, 4) ground-truth camera pose.
        pose_gt: ground-truth robot pose (x, y, yaw) when the image was taken.
        odom: wheel-odometry pose (odometry frame, starts at (0, 0, 0)).
        cmd: command (v, w) applied from t to t + dt.
        mode: ``"spin"``, ``"frontier"`` or ``"revisit"`` (goal drives: ``"wait"``, ``"drive"``, ``"dwell"``).
        collided: the step after this frame hit an obstacle.
        segment: continuous-motion segment (always 0 in exploration; goal drives number their drives).
    """

    index: int
    t: float
    rgb: NDArray[np.uint8]
    depth: NDArray[np.float32]
    T_world_cam: F64
    pose_gt: tuple[float, float, float]
    odom: tuple[float, float, float]
    cmd: tuple[float, float]
    mode: str
    collided: bool
    segment: int = 0


class ExplorationMap:
    """The robot's own 2D map built from depth images (same cell layout as the ground-truth grid).

    Args:
        grid: ground-truth grid (only its geometry -- origin, resolution, shape, band, radius -- is used).
        K: (3, 3) camera intrinsics of the depth images.
        forbidden: (H, W) bool cells the robot must not enter (no_explore regions).
    """

    def __init__(self, grid: OccupancyGrid, K: F64, forbidden: NDArray[np.bool_]) -> None:
        self.origin = grid.origin
        self.res = grid.resolution
        self.shape = grid.shape
        self.z_band = grid.z_band
        self.radius = grid.robot_radius
        self.K = np.asarray(K, dtype=np.float64)
        self.state = np.zeros(self.shape, dtype=np.int8)
        self.forbidden = forbidden

    def _cells(self, xy: F64) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
        j = np.floor((xy[:, 0] - self.origin[0]) / self.res).astype(np.int64)
        i = np.floor((xy[:, 1] - self.origin[1]) / self.res).astype(np.int64)
        ok = (i >= 0) & (i < self.shape[0]) & (j >= 0) & (j < self.shape[1])
        return i, j, ok

    def integrate(
        self, depth: NDArray[np.float32], T_world_cam: F64, max_range: float, col_stride: int, row_stride: int
    ) -> None:
        """Update the map with one depth image ((H, W) z-depth) taken at ``T_world_cam``."""
        H, W = depth.shape
        vs = np.arange(row_stride // 2, H, row_stride)
        us = np.arange(col_stride // 2, W, col_stride)
        z = depth[np.ix_(vs, us)].astype(np.float64)
        uu, vv = np.meshgrid(us + 0.5, vs + 0.5)
        K = self.K
        Xc = np.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], axis=-1)
        R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        finite = np.isfinite(z)
        Xw = np.where(finite[..., None], Xc, 0.0) @ R.T + t
        horiz = np.hypot(Xw[..., 0] - t[0], Xw[..., 1] - t[1])
        z0, z1 = self.z_band
        floor = finite & (Xw[..., 2] <= 0.5 * z0) & (horiz <= max_range)
        obst = finite & (Xw[..., 2] > z0) & (Xw[..., 2] <= z1) & (horiz <= max_range)
        # Free space: per image column the segment camera -> farthest visible floor point.
        hmask = np.where(floor, horiz, -1.0)
        best = np.argmax(hmask, axis=0)
        cols = np.nonzero(hmask[best, np.arange(len(us))] > 0)[0]
        if len(cols):
            ends = Xw[best[cols], cols, :2]
            L = np.linalg.norm(ends - t[:2], axis=1)
            k = np.ceil(L / (0.5 * self.res)).astype(np.int64) + 1
            seg = np.repeat(np.arange(len(cols)), k)
            start = np.repeat(np.cumsum(k) - k, k)
            s = (np.arange(k.sum()) - start) / np.maximum(np.repeat(k, k) - 1, 1)
            pts = t[:2] + s[:, None] * (ends - t[:2])[seg]
            i, j, ok = self._cells(pts)
            i, j = i[ok], j[ok]
            keep = self.state[i, j] != OCC
            self.state[i[keep], j[keep]] = FREE
        if obst.any():
            i, j, ok = self._cells(Xw[obst][:, :2])
            self.state[i[ok], j[ok]] = OCC

    def mark_footprint(self, x: float, y: float) -> None:
        """Mark the robot's own footprint as free (it stands there)."""
        r = int(math.ceil(self.radius / self.res))
        ci, cj, _ = self._cells(np.array([[x, y]]))
        di, dj = np.mgrid[-r : r + 1, -r : r + 1]
        sel = (di * di + dj * dj) * self.res**2 <= self.radius**2
        i, j = ci[0] + di[sel], cj[0] + dj[sel]
        ok = (i >= 0) & (i < self.shape[0]) & (j >= 0) & (j < self.shape[1])
        i, j = i[ok], j[ok]
        keep = self.state[i, j] != OCC
        self.state[i[keep], j[keep]] = FREE

    def traversable(self) -> tuple[NDArray[np.bool_], NDArray[np.float32]]:
        """(trav (H, W) bool, clearance (H, W) float32 m) of the known map."""
        occ = self.state == OCC
        clear = (
            (ndimage.distance_transform_edt(~occ) * self.res).astype(np.float32)
            if occ.any()
            else np.full(self.shape, 1e3, dtype=np.float32)
        )
        trav = (self.state == FREE) & (clear - 0.5 * self.res >= self.radius) & ~self.forbidden
        return trav, clear

    def frontiers(self, trav: NDArray[np.bool_], min_cells: int) -> NDArray[np.bool_]:
        """(H, W) bool frontier cells: traversable, next to unknown, in clusters of >= ``min_cells``."""
        unk = self.state == UNKNOWN
        nb = np.zeros_like(unk)
        nb[1:] |= unk[:-1]
        nb[:-1] |= unk[1:]
        nb[:, 1:] |= unk[:, :-1]
        nb[:, :-1] |= unk[:, 1:]
        fr = trav & nb
        lab, n = ndimage.label(fr, structure=np.ones((3, 3), dtype=bool))
        if n == 0:
            return fr
        sizes = np.bincount(lab.ravel())
        good = sizes >= min_cells
        good[0] = False
        return good[lab]


def pursuit_command(
    path: F64, pose: tuple[float, float, float], lookahead: float, robot_cfg: RobotConfig
) -> tuple[float, float, float]:
    """Pure pursuit along a polyline: aim at the first path point ``lookahead`` beyond the nearest one.

    Args:
        path: (N, 2) world xy, N >= 1.
        pose: robot pose (x, y, yaw).
        lookahead: look-ahead distance (m).
        robot_cfg: the robot's limits.

    Returns:
        ``(v, w, err)``: forward speed (cos^2 of the heading error, 0 beyond 1 rad: turn in place first), turn
        rate (1.5 x error, clipped) and the heading error (rad). The caller limits v near the path's end.
    """
    x, y, yaw = pose
    d = np.hypot(path[:, 0] - x, path[:, 1] - y)
    k0 = int(np.argmin(d))
    ahead = np.nonzero(d[k0:] >= lookahead)[0]
    kk = k0 + int(ahead[0]) if len(ahead) else len(path) - 1
    gx, gy = path[kk]
    err = float(wrap_angle(math.atan2(gy - y, gx - x) - yaw))
    w = float(np.clip(1.5 * err, -robot_cfg.w_max, robot_cfg.w_max))
    v = robot_cfg.v_max * max(0.0, math.cos(err)) ** 2 if abs(err) < 1.0 else 0.0
    return v, w, err


def _forbidden_mask(scene: Scene, grid: OccupancyGrid, dilate_m: float) -> NDArray[np.bool_]:
    polys = [np.asarray(r["polygon"], dtype=np.float64) for r in scene.metadata().get("no_explore", [])]
    mask = rasterize_polygons(polys, grid.shape, grid.origin, grid.resolution)
    if mask.any() and dilate_m > 0:
        mask = ndimage.distance_transform_edt(~mask) * grid.resolution <= dilate_m
    return mask


def explore(
    scene: Scene,
    renderer: Renderer,
    robot_cfg: RobotConfig,
    grid: OccupancyGrid,
    cfg: ExploreConfig,
    on_progress: Callable[[int, int], None] | None = None,
) -> Iterator[ExploreFrame]:
    """Drive the robot with frontier exploration and yield exactly ``cfg.db_size`` frames, 0.5 s apart.

    Args:
        scene: the scene (its ``no_explore`` regions are respected).
        renderer: renderer of the scene (camera on the robot).
        robot_cfg: robot configuration (limits, radius, odometry noise).
        grid: ground-truth traversability grid (for the simulator's collisions and the start pose).
        cfg: exploration settings.
        on_progress: called with (frames done, total) after each frame.

    Yields:
        :class:`ExploreFrame` objects in time order.

    Raises:
        ConfigError: the grid's robot radius differs from ``robot_cfg.radius``, or the start is not free.
    """
    if abs(grid.robot_radius - robot_cfg.radius) > 1e-9:
        raise ConfigError(f"grid robot_radius {grid.robot_radius} != RobotConfig.radius {robot_cfg.radius}")
    rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), 0xE7]))
    forbidden = _forbidden_mask(scene, grid, robot_cfg.radius)
    start: tuple[float, float, float]
    if cfg.start is not None:
        start = (float(cfg.start[0]), float(cfg.start[1]), float(cfg.start[2]))
    else:
        cand = (
            grid.free
            & ~forbidden
            & (grid.clearance >= robot_cfg.radius + 0.3)
            & grid.largest_component_mask()
        )
        ii, jj = np.nonzero(cand)
        if len(ii) == 0:
            ii, jj = np.nonzero(grid.free & ~forbidden)
        if len(ii) == 0:
            raise ConfigError("no free start position outside the no_explore regions")
        k = int(rng.integers(len(ii)))
        cx, cy = grid.cell_center(ii[k], jj[k])
        start = (float(cx), float(cy), float(rng.uniform(-math.pi, math.pi)))
    robot = RobotSim(
        grid, robot_cfg, start, np.random.default_rng(np.random.SeedSequence([int(cfg.seed), 0x0D]))
    )
    emap = ExplorationMap(grid, renderer.K, forbidden)
    H, W = grid.shape
    res = grid.resolution

    spin_left = int(math.ceil(2.0 * math.pi / (robot_cfg.w_max * robot_cfg.dt))) if cfg.initial_spin else 0
    path: F64 = np.zeros((0, 2))
    target: tuple[float, float] | None = None
    mode = "spin" if spin_left else "frontier"
    blacklist = np.zeros(grid.shape, dtype=bool)
    visited = np.zeros(grid.shape, dtype=bool)
    since_plan = 10**9
    best_dist, no_progress = math.inf, 0
    explored = False

    def plan(keep: tuple[float, float] | None) -> None:
        """Re-plan to the nearest frontier, or (revisit mode) to ``keep`` or a new random target."""
        nonlocal path, target, mode, explored
        x, y, _ = robot.pose
        trav, clear = emap.traversable()
        ci, cj = int((y - grid.origin[1]) // res), int((x - grid.origin[0]) // res)
        trav[max(ci - 1, 0) : ci + 2, max(cj - 1, 0) : cj + 2] |= (
            emap.state[max(ci - 1, 0) : ci + 2, max(cj - 1, 0) : cj + 2] == FREE
        )
        cost = (1.0 + cfg.wall_cost * np.clip(1.0 - (clear - robot_cfg.radius) / 0.5, 0.0, 1.0)).astype(
            np.float32
        )
        src = np.array([ci * W + cj], dtype=np.int64)
        dist, pred = dijkstra(trav, src, np.zeros(1), res, cost=cost)
        goal_idx = -1
        if not explored:
            fr = emap.frontiers(trav, cfg.min_frontier_cells) & ~blacklist & np.isfinite(dist)
            fr &= dist > 2 * res
            if fr.any():
                flat = np.where(fr.ravel(), dist.ravel(), np.inf)
                goal_idx = int(np.argmin(flat))
                mode = "frontier"
            else:
                explored = True
        if goal_idx < 0 and keep is not None:
            ki, kj = grid.world_to_cell(keep[0], keep[1])
            if 0 <= ki < H and 0 <= kj < W and np.isfinite(dist[ki, kj]):
                goal_idx = int(ki) * W + int(kj)
        if goal_idx < 0:
            mode = "revisit"
            ok = np.isfinite(dist) & trav & (dist >= cfg.revisit_min_dist)
            if not ok.any():
                ok = np.isfinite(dist) & trav & (dist > 2 * res)
            cand = np.flatnonzero(ok.ravel())
            if len(cand) == 0:
                path, target = np.zeros((0, 2)), None
                return
            # Coverage: among random candidates, go where the robot has been least (farthest from its track).
            pick = cand[rng.choice(len(cand), size=min(64, len(cand)), replace=False)]
            far = (
                ndimage.distance_transform_edt(~visited).ravel()[pick]
                if visited.any()
                else np.ones(len(pick))
            )
            goal_idx = int(pick[int(np.argmax(far))])
        cells = backtrack(pred, goal_idx)
        cx, cy = grid.cell_center(cells // W, cells % W)
        path = np.stack([cx, cy], axis=1)
        target = (float(path[-1, 0]), float(path[-1, 1]))

    for idx in range(cfg.db_size):
        x, y, yaw = robot.pose
        T = renderer.camera_pose(x, y, yaw)
        r = renderer.render(T)
        emap.mark_footprint(x, y)
        vi, vj = grid.world_to_cell(x, y)
        if 0 <= vi < H and 0 <= vj < W:
            visited[vi, vj] = True
        emap.integrate(r.depth, T, cfg.max_range, cfg.col_stride, cfg.row_stride)
        # ------------------------------------------------------------ decide the command
        if spin_left > 0:
            spin_left -= 1
            v, w, cur_mode = min(cfg.spin_speed, robot_cfg.v_max), robot_cfg.w_max, "spin"
        else:
            reached = target is not None and math.hypot(target[0] - x, target[1] - y) < cfg.goal_tolerance
            if reached and target is not None and mode == "frontier":
                ti, tj = grid.world_to_cell(target[0], target[1])
                blacklist[max(int(ti) - 6, 0) : int(ti) + 7, max(int(tj) - 6, 0) : int(tj) + 7] = True
            if target is None or reached or since_plan >= cfg.replan_every or len(path) == 0:
                if reached or target is None:
                    best_dist, no_progress = math.inf, 0
                plan(None if (reached or target is None or mode != "revisit") else target)
                since_plan = 0
            since_plan += 1
            v, w = 0.0, robot_cfg.w_max
            if len(path):
                v, w, _ = pursuit_command(path, (x, y, yaw), cfg.lookahead, robot_cfg)
                remaining = math.hypot(path[-1, 0] - x, path[-1, 1] - y)
                v = min(v, remaining / robot_cfg.dt)
                if remaining < best_dist - 0.05:
                    best_dist, no_progress = remaining, 0
                else:
                    no_progress += 1
                if no_progress >= cfg.stuck_steps and target is not None:
                    ti, tj = grid.world_to_cell(target[0], target[1])
                    blacklist[max(int(ti) - 4, 0) : int(ti) + 5, max(int(tj) - 4, 0) : int(tj) + 5] = True
                    target, path, best_dist, no_progress = None, np.zeros((0, 2)), math.inf, 0
            cur_mode = mode
        odom_now = robot.odom
        step = robot.step(v, w)
        frame = ExploreFrame(
            idx,
            idx * robot_cfg.dt,
            r.rgb,
            r.depth,
            T,
            (x, y, yaw),
            odom_now,  # type: ignore[arg-type]
            step.cmd,
            cur_mode,
            step.collided,
        )
        if on_progress is not None:
            on_progress(idx + 1, cfg.db_size)
        yield frame
