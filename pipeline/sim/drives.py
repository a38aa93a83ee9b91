"""Goal drives: short shortest-path drives from random poses to random goals, for VNM training data.

Frontier exploration moves smoothly, so in its frames the next motion is predictable from the past frames alone
and a policy trained on them learns to ignore its goal image (``tools/probe_vnm.py``). Here every drive starts
standing still at a random heading, waits ``wait_frames`` steps (the VNM's context then shows one view only),
turns towards a goal 1.5 - 6 m away along the shortest path (on a tight arc where there is room) and stops
there: the first motion of a drive is decided by the goal alone, which is the situation of a navigation
episode's first steps. Drives are independent segments (the robot is placed at the next start), numbered in
:attr:`ExploreFrame.segment` order.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import ConfigError
from pipeline.sim.explore import ExploreFrame, pursuit_command
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.render import Renderer
from pipeline.sim.robot import RobotConfig, RobotSim
from pipeline.sim.scenes import Scene

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class DriveConfig:
    """Args:
    num_frames: frames to record in total (drives are cut at the end).
    seed: start poses, goals and odometry noise.
    min_goal_m, max_goal_m: geodesic start-goal distance range (m).
    wait_frames: stationary frames at the start of each drive.
    dwell_frames: stationary frames at the goal.
    max_drive_frames: a drive that has not arrived after this many frames ends there.
    lookahead: pure-pursuit look-ahead along the path (m).
    goal_tolerance: arrival radius (m).
    wall_cost: extra path cost near walls (keeps the drive away from them, as in exploration).
    min_clearance: extra clearance (m) of start and goal positions beyond the robot radius.
    turn_speed: forward speed (m/s) while turning towards the path (heading error > 1 rad). NoMaD's
        waypoints are positions only: a turn in place labels them all zero, which tells the policy nothing
        about the goal's direction; a slow arc (radius turn_speed / w_max, 0.16 m) does.
    arc_room_m: clearance beyond the robot radius needed to turn on an arc rather than in place (m).
    max_bumps: a drive ends after this many collided steps (stuck against a wall).
    """

    num_frames: int = 400
    seed: int = 0
    min_goal_m: float = 1.5
    max_goal_m: float = 6.0
    wait_frames: int = 3
    dwell_frames: int = 2
    max_drive_frames: int = 160
    lookahead: float = 0.45
    goal_tolerance: float = 0.12
    wall_cost: float = 4.0
    min_clearance: float = 0.1
    turn_speed: float = 0.08
    arc_room_m: float = 0.35
    max_bumps: int = 4

    def __post_init__(self) -> None:
        if self.num_frames < 1:
            raise ConfigError(f"DriveConfig.num_frames={self.num_frames} must be >= 1")
        if not 0.0 < self.min_goal_m < self.max_goal_m:
            raise ConfigError(f"DriveConfig: need 0 < min_goal_m ({self.min_goal_m}) < max_goal_m "
                              f"({self.max_goal_m})")
        for name in ("wait_frames", "dwell_frames"):
            if getattr(self, name) < 0:
                raise ConfigError(f"DriveConfig.{name}={getattr(self, name)} must be >= 0")
        if self.max_drive_frames < 2:
            raise ConfigError(f"DriveConfig.max_drive_frames={self.max_drive_frames} must be >= 2")


def _sample_drive(
    grid: OccupancyGrid, cfg: DriveConfig, rng: np.random.Generator, cost: NDArray[np.float32]
) -> tuple[tuple[float, float, float], F64] | None:
    """A random start pose and the shortest path from it to a goal within the distance range (or None)."""
    a = grid.sample_free(rng, min_clearance=cfg.min_clearance)
    cand = grid.sample_free(rng, n=32, min_clearance=cfg.min_clearance)
    d_eu = np.hypot(cand[:, 0] - a[0], cand[:, 1] - a[1])
    cand = cand[(d_eu >= cfg.min_goal_m * 0.5) & (d_eu <= cfg.max_goal_m)]
    for b in cand:
        path = grid.shortest_path((float(a[0]), float(a[1])), (float(b[0]), float(b[1])), cost=cost, smooth=True)
        if len(path) < 2:
            continue
        length = float(np.sum(np.hypot(*np.diff(path, axis=0).T)))
        if cfg.min_goal_m <= length <= cfg.max_goal_m:
            return (float(a[0]), float(a[1]), float(rng.uniform(-math.pi, math.pi))), path
    return None


def expert_command(path: F64, pose: tuple[float, float, float], grid: OccupancyGrid, robot_cfg: RobotConfig,
                   lookahead: float, turn_speed: float, arc_room_m: float,
                   bumped: bool = False) -> tuple[float, float, float]:
    """The driving expert: pure pursuit along ``path``, turning on a slow arc where there is room.

    Args:
        path: (N, 2) dense path.
        pose: robot pose (x, y, yaw).
        grid: traversability grid (its clearance decides where an arc fits).
        robot_cfg: the robot's limits and radius.
        lookahead: pure-pursuit look-ahead (m).
        turn_speed: forward speed (m/s) kept while turning where there is room (NoMaD's waypoints are
            positions: a turn in place would label them all zero).
        arc_room_m: clearance beyond the robot radius needed for the arc.
        bumped: the robot collided since it last faced the path: turn in place until it does.

    Returns:
        ``(v, w, heading error)``; the caller limits v near the path's end.
    """
    x, y, _ = pose
    v, w, err = pursuit_command(path, pose, lookahead, robot_cfg)
    ci, cj = grid.world_to_cell(x, y)
    roomy = float(grid.clearance[int(ci), int(cj)]) >= robot_cfg.radius + arc_room_m
    if roomy and (not bumped or abs(err) < 1.0):  # near walls or after a collision: turn in place
        v = max(v, turn_speed)
    return v, w, err


def densify(path: F64, step: float = 0.05) -> F64:
    """Resample a polyline at ``step`` spacing (pure pursuit needs points between the string-pulled corners)."""
    seg = np.hypot(*np.diff(path, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, s[-1], max(2, int(math.ceil(s[-1] / step)) + 1))
    return np.stack([np.interp(q, s, path[:, 0]), np.interp(q, s, path[:, 1])], axis=1)


def goal_drives(
    scene: Scene,
    renderer: Renderer,
    robot_cfg: RobotConfig,
    grid: OccupancyGrid,
    cfg: DriveConfig,
    on_progress: Callable[[int, int], None] | None = None,
) -> Iterator[ExploreFrame]:
    """Record ``cfg.num_frames`` frames of goal drives, 0.5 s apart.

    Args:
        scene: the scene (only its geometry matters here).
        renderer: renderer of the scene (camera on the robot).
        robot_cfg: robot limits, radius and odometry noise.
        grid: ground-truth traversability grid (inflated by the robot radius).
        cfg: drive settings.
        on_progress: called with (frames done, total) after each frame.

    Yields:
        :class:`ExploreFrame` objects; ``segment`` is the drive's number, ``mode`` is ``wait``, ``drive`` or
        ``dwell``. Odometry restarts at (0, 0, 0) with each drive.

    Raises:
        ConfigError: the grid's robot radius differs from ``robot_cfg.radius``, or no drive fits the scene.
    """
    del scene
    if abs(grid.robot_radius - robot_cfg.radius) > 1e-9:
        raise ConfigError(f"grid robot_radius {grid.robot_radius} != RobotConfig.radius {robot_cfg.radius}")
    rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), 0xD7]))
    noise = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), 0x0D]))
    cost = (1.0 + cfg.wall_cost * np.clip(1.0 - (grid.clearance - robot_cfg.radius) / 0.5, 0.0, 1.0)).astype(
        np.float32)
    idx, segment, failures = 0, 0, 0
    while idx < cfg.num_frames:
        drawn = _sample_drive(grid, cfg, rng, cost)
        if drawn is None:
            failures += 1
            if failures >= 50:
                raise ConfigError(f"no goal drive of {cfg.min_goal_m}-{cfg.max_goal_m} m fits this scene")
            continue
        start, path = drawn
        path = densify(path)
        robot = RobotSim(grid, robot_cfg, start, noise)
        goal = (float(path[-1, 0]), float(path[-1, 1]))
        wait, dwell, k = cfg.wait_frames, cfg.dwell_frames, 0
        bumped, bumps = False, 0
        while idx < cfg.num_frames and k < cfg.max_drive_frames:
            x, y, yaw = robot.pose
            remaining = math.hypot(goal[0] - x, goal[1] - y)
            if wait > 0:
                wait -= 1
                v, w, mode = 0.0, 0.0, "wait"
            elif remaining < cfg.goal_tolerance:
                if dwell == 0:
                    break
                dwell -= 1
                v, w, mode = 0.0, 0.0, "dwell"
            else:
                v, w, err = expert_command(path, (x, y, yaw), grid, robot_cfg, cfg.lookahead, cfg.turn_speed,
                                           cfg.arc_room_m, bumped)
                if abs(err) < 1.0:
                    bumped = False
                v, mode = min(v, remaining / robot_cfg.dt), "drive"
            T = renderer.camera_pose(x, y, yaw)
            r = renderer.render(T)
            odom_now = robot.odom
            step = robot.step(v, w)
            bumped = bumped or step.collided
            bumps += int(step.collided)
            yield ExploreFrame(idx, idx * robot_cfg.dt, r.rgb, r.depth, T, (x, y, yaw),
                               odom_now, step.cmd, mode, step.collided, segment)  # type: ignore[arg-type]
            idx += 1
            k += 1
            if on_progress is not None:
                on_progress(idx, cfg.num_frames)
            if bumps > cfg.max_bumps:  # stuck: end this drive rather than record frames against a wall
                break
        segment += 1
