"""Tracking drives: VNM training data that looks like deployment, with an expert that labels every state.

A navigation episode at deployment is a start pose (random heading), a target sequence rendered along the
shortest path 0.5 m apart (the ``targets`` stage), and the goal image at the goal pose. A tracking drive is
the same, recorded in a training scene:

* the episode is sampled as the ``episodes`` stage samples them (geodesic range, random start and goal
  headings), the start moved off the path by up to ``start_offset_m``;
* the targets are the poses of :func:`pipeline.nav.astar.resample_path` on the smooth shortest path (what
  ``targets`` with ``method=oracle`` renders), then the goal pose;
* the driver is the **expert** (pure pursuit along that path, turning on an arc where there is room) with
  DART-style noise on the *executed* command (Laskey et al. 2017): a slowly varying turn-rate offset, a
  speed scale, and now and then a burst of random commands that pushes the robot off the path; or any other
  driver (:class:`Driver`; a learner's policy for DAgger, Ross et al. 2011);
* every recorded state is labelled by the noise-free expert from that state (:func:`expert_labels`): its next
  ``len_traj_pred`` positions in the robot frame (the action label) and, for every target, the number of
  steps the expert needs to reach it (the temporal-distance label; a target already passed costs the turn
  back, ``passed_penalty_steps`` plus its distance).

Labels never come from the executed (noisy) trajectory: the noise only decides which states are visited.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import ConfigError
from pipeline.sim.drives import densify, expert_command
from pipeline.sim.episodes import sample_episodes
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.render import Renderer
from pipeline.sim.robot import RobotConfig, RobotSim

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class TrackConfig:
    """Args:
    num_frames: frames to record in the scene (episodes are cut at the end).
    seed: episodes, start offsets and noise.
    min_geodesic, max_geodesic: episode start-goal geodesic range (m).
    spacing: distance between target views (m; the ``targets`` stage's 0.5).
    start_offset_m: standard deviation of the start position's offset from the path start (m).
    max_episode_frames: an episode that has not arrived after this many frames ends there.
    dwell_frames: stationary frames recorded at the goal (the expert's "arrived": stay).
    stuck_frames: an episode ends when the robot moved less than 5 cm over this many frames.
    goal_tolerance: arrival radius of the expert (m).
    noise_w: standard deviation of the turn-rate offset added to the executed command (rad/s).
    noise_w_corr: AR(1) correlation of that offset from one step to the next.
    noise_v: standard deviation of the relative speed error of the executed command.
    burst_prob: per-step probability of a burst of random commands (a disturbance off the path).
    burst_steps: (min, max) length of a burst (steps).
    horizon: steps of the noise-free expert rollout that labels a state (distances beyond are clipped).
    len_traj_pred: waypoints of the action label.
    passed_penalty_steps: temporal distance added for a target behind the robot (turning back: pi / w_max / dt).
    replan_m: a state further than this from the path is labelled along a fresh shortest path (see off_path).
    off_path: where that fresh path goes: ``goal`` (straight to the goal, leaving the targets aside) or
        ``rejoin`` (back to the reference path ``rejoin_ahead_m`` beyond its nearest point, then along it): the
        label then heads for the target views the goal images show, DART's "correction back towards the path".
    rejoin_ahead_m: with off_path=rejoin, how far along the path beyond its nearest point the fresh path joins.
    lookahead, turn_speed, arc_room_m: the expert's pure pursuit (as the goal drives').
    label_min_speed: least forward speed (m/s) of the rollout that labels a state, while the drive itself still
        turns in place near walls. 0: the label turns in place too, and a turn of more than ``len_traj_pred`` x
        ``w_max`` x dt (2 rad) labels all the waypoints zero, which is the label of "arrived" (NoMaD's waypoints
        are positions): 6.5 % of the expert drives' states were such mid-path "stops". > 0: the label is a tight
        arc that says which way to turn.
    """

    num_frames: int = 400
    seed: int = 0
    min_geodesic: float = 2.0
    max_geodesic: float = 10.0
    spacing: float = 0.5
    start_offset_m: float = 0.15
    max_episode_frames: int = 200
    dwell_frames: int = 2
    stuck_frames: int = 20
    goal_tolerance: float = 0.12
    noise_w: float = 0.35
    noise_w_corr: float = 0.8
    noise_v: float = 0.2
    burst_prob: float = 0.05
    burst_steps: tuple[int, int] = (3, 10)
    horizon: int = 24
    len_traj_pred: int = 8
    passed_penalty_steps: float = 12.0
    replan_m: float = 0.5
    off_path: str = "goal"
    rejoin_ahead_m: float = 1.0
    lookahead: float = 0.45
    turn_speed: float = 0.08
    arc_room_m: float = 0.35
    label_min_speed: float = 0.0

    def __post_init__(self) -> None:
        if self.num_frames < 1 or self.max_episode_frames < 2:
            raise ConfigError("TrackConfig: num_frames >= 1 and max_episode_frames >= 2 required")
        if not 0.0 < self.min_geodesic < self.max_geodesic:
            raise ConfigError(f"TrackConfig: need 0 < min_geodesic ({self.min_geodesic}) < max_geodesic "
                              f"({self.max_geodesic})")
        if self.spacing <= 0 or self.horizon < self.len_traj_pred or self.len_traj_pred < 1:
            raise ConfigError("TrackConfig: spacing > 0 and horizon >= len_traj_pred >= 1 required")
        if not 0.0 <= self.noise_w_corr < 1.0 or min(self.noise_w, self.noise_v, self.burst_prob) < 0:
            raise ConfigError("TrackConfig: noise_w_corr in [0, 1), noise levels >= 0 required")
        if self.off_path not in ("goal", "rejoin") or not self.rejoin_ahead_m >= 0:
            raise ConfigError(f"TrackConfig.off_path: {self.off_path!r} must be 'goal' or 'rejoin' "
                              f"(rejoin_ahead_m >= 0, got {self.rejoin_ahead_m})")
        if not 0.0 <= self.label_min_speed:
            raise ConfigError(f"TrackConfig.label_min_speed: {self.label_min_speed!r} must be >= 0")
        if not 1 <= self.burst_steps[0] <= self.burst_steps[1]:
            raise ConfigError(f"TrackConfig.burst_steps: {self.burst_steps} must be 1 <= min <= max")


@dataclass
class TrackEpisode:
    """One recorded tracking drive.

    Attributes:
        frames: (T, H, W, 3) uint8 observations, 0.5 s apart.
        poses: (T, 3) true poses (x, y, yaw).
        actions: (T, len_traj_pred, 2) expert waypoints in the robot frame (m).
        target_steps: (T, M) expert steps to reach each target (M = targets incl. the goal).
        target_passed: (T, M) the target is behind the robot (its steps are the turn-back penalty).
        target_images: (M, H, W, 3) uint8 target views; the last is the goal image.
        target_poses: (M, 3) their poses.
    """

    frames: NDArray[np.uint8]
    poses: F64
    actions: F64
    target_steps: F64
    target_passed: NDArray[np.bool_]
    target_images: NDArray[np.uint8]
    target_poses: F64


class Driver(Protocol):
    """Chooses the executed command of a tracking drive (the expert's with noise, or a learner's)."""

    def reset(self, episode: TrackEpisode) -> None:
        """A new episode starts (its targets are known; its frames are empty)."""

    def command(self, rgb: NDArray[np.uint8], pose: tuple[float, float, float],
                expert: tuple[float, float]) -> tuple[float, float] | None:
        """The command to execute at this state, given the observation and the expert's clean command; None
        ends the episode (the driver stopped)."""


@dataclass
class NoisyExpert:
    """The expert's command with DART noise: AR(1) turn-rate offset, speed scale, random bursts."""

    cfg: TrackConfig
    robot: RobotConfig
    rng: np.random.Generator
    _w_off: float = 0.0
    _burst: int = 0
    _burst_cmd: tuple[float, float] = (0.0, 0.0)

    def reset(self, episode: TrackEpisode) -> None:
        del episode
        self._w_off, self._burst = 0.0, 0

    def command(self, rgb: NDArray[np.uint8], pose: tuple[float, float, float],
                expert: tuple[float, float]) -> tuple[float, float]:
        del rgb, pose
        c, rc = self.cfg, self.robot
        self._w_off = c.noise_w_corr * self._w_off + math.sqrt(1 - c.noise_w_corr**2) * c.noise_w * float(
            self.rng.standard_normal())
        if self._burst == 0 and self.rng.random() < c.burst_prob:
            self._burst = int(self.rng.integers(c.burst_steps[0], c.burst_steps[1] + 1))
            self._burst_cmd = (float(self.rng.uniform(0.0, rc.v_max)), float(self.rng.uniform(-rc.w_max, rc.w_max)))
        if self._burst > 0:
            self._burst -= 1
            return self._burst_cmd
        v, w = expert
        return v * max(0.0, 1.0 + c.noise_v * float(self.rng.standard_normal())), w + self._w_off


def reference_path(grid: OccupancyGrid, start: tuple[float, float, float], goal: tuple[float, float, float],
                   spacing: float) -> tuple[F64, F64]:
    """(dense path (N, 2), target poses (M, 3)): the oracle's targets along the smooth shortest path, then the
    goal pose with its own heading (the goal image)."""
    from pipeline.nav.astar import resample_path

    path = grid.shortest_path((start[0], start[1]), (goal[0], goal[1]), smooth=True)
    if len(path) < 2:
        return np.zeros((0, 2)), np.zeros((0, 3))
    poses = resample_path(path, spacing)[1:]
    targets = np.concatenate([poses, np.array([goal], dtype=np.float64)])
    return densify(path), targets


def expert_labels(grid: OccupancyGrid, robot_cfg: RobotConfig, path: F64, targets: F64,
                  pose: tuple[float, float, float], cfg: TrackConfig) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Label a state with the noise-free expert's rollout from it.

    Args:
        grid: traversability grid.
        robot_cfg: the robot.
        path: (N, 2) dense reference path (ends at the goal).
        targets: (M, 3) target poses.
        pose: the state.
        cfg: horizon, waypoint count, pursuit settings.

    Returns:
        ``(waypoints (len_traj_pred, 2) in the robot frame (m), steps (M,), passed (M,))``: a target's steps are
        the rollout
        step of its closest approach plus the remaining gap at 0.125 m per step (``v_max dt``), clipped to the
        horizon plus that gap; a target behind the robot that the rollout only moves away from costs
        ``passed_penalty_steps`` plus its distance.
    """
    robot = RobotSim(grid, robot_cfg, pose, np.random.default_rng(0))
    goal = path[-1]
    off = np.hypot(path[:, 0] - pose[0], path[:, 1] - pose[1])
    if float(np.min(off)) > cfg.replan_m and cfg.off_path == "rejoin":
        # Far off the path: back to it a little ahead of its nearest point, then along it (towards the targets).
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path[:, :2], axis=0).T))])
        j = min(int(np.searchsorted(arc, arc[int(np.argmin(off))] + cfg.rejoin_ahead_m)), len(path) - 1)
        fresh = grid.shortest_path((pose[0], pose[1]), (float(path[j, 0]), float(path[j, 1])), smooth=True)
        if len(fresh) >= 2:
            path = np.concatenate([densify(fresh), path[j + 1:, :2]])
    elif float(np.min(off)) > cfg.replan_m:
        # Far off the path (a learner's state): the expert re-plans to the goal from where it is.
        fresh = grid.shortest_path((pose[0], pose[1]), (float(goal[0]), float(goal[1])), smooth=True)
        if len(fresh) >= 2:
            path = densify(fresh)
    traj = [pose]
    for _ in range(cfg.horizon):
        x, y, yaw = robot.pose
        remaining = math.hypot(goal[0] - x, goal[1] - y)
        if remaining < cfg.goal_tolerance:
            v, w = 0.0, 0.0
        else:
            v, w, _ = expert_command(path, robot.pose, grid, robot_cfg, cfg.lookahead, cfg.turn_speed,
                                     cfg.arc_room_m)
            v = min(max(v, cfg.label_min_speed), remaining / robot_cfg.dt)
        robot.step(v, w)
        traj.append(robot.pose)
    tr = np.array(traj, dtype=np.float64)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    local = (tr[1 : cfg.len_traj_pred + 1, :2] - tr[0, :2]) @ np.array([[c, -s], [s, c]])
    step_m = robot_cfg.v_max * robot_cfg.dt
    d = np.linalg.norm(tr[:, None, :2] - targets[None, :, :2], axis=2)  # (H + 1, M)
    j = np.argmin(d, axis=0)
    gap = d[j, np.arange(len(targets))]
    steps = j + gap / step_m
    rel = (targets[:, :2] - tr[0, :2]) @ np.array([[c, -s], [s, c]])
    passed = (j == 0) & (rel[:, 0] < 0) & (gap > cfg.goal_tolerance)
    steps = np.where(passed, cfg.passed_penalty_steps + gap / step_m, steps)
    return local, steps, passed


def tracking_drives(
    renderer: Renderer,
    grid: OccupancyGrid,
    robot_cfg: RobotConfig,
    cfg: TrackConfig,
    driver: Driver | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> list[TrackEpisode]:
    """Record ``cfg.num_frames`` frames of tracking drives in one scene.

    Args:
        renderer: renderer of the scene at the training resolution.
        grid: traversability grid (inflated by the robot radius).
        robot_cfg: robot limits and radius.
        cfg: drive settings.
        driver: who drives (default: the expert with DART noise, seeded by ``cfg.seed``).
        on_progress: called with (frames done, total).

    Returns:
        The episodes, in order (the last one may be cut short).

    Raises:
        ConfigError: the grid's robot radius differs from ``robot_cfg.radius``, or no episode fits the scene.
    """
    if abs(grid.robot_radius - robot_cfg.radius) > 1e-9:
        raise ConfigError(f"grid robot_radius {grid.robot_radius} != RobotConfig.radius {robot_cfg.radius}")
    rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), 0x7C]))
    drv = driver if driver is not None else NoisyExpert(cfg, robot_cfg, np.random.default_rng(
        np.random.SeedSequence([int(cfg.seed), 0xDA])))
    out: list[TrackEpisode] = []
    total, failures, k = 0, 0, 0
    while total < cfg.num_frames:
        specs = sample_episodes(grid, 1, cfg.min_geodesic, int(rng.integers(2**31)), max_geodesic=cfg.max_geodesic)
        start, goal = specs[0].start, specs[0].goal
        path, targets = reference_path(grid, start, goal, cfg.spacing)
        off = rng.normal(0.0, cfg.start_offset_m, size=2)
        if grid.is_free(start[0] + off[0], start[1] + off[1]):
            start = (start[0] + float(off[0]), start[1] + float(off[1]), start[2])
        if len(targets) < 2:
            failures += 1
            if failures >= 50:
                raise ConfigError(f"no tracking episode of {cfg.min_geodesic}-{cfg.max_geodesic} m fits this scene")
            continue
        images = np.stack([renderer.render_pose(*map(float, p)).rgb for p in targets])
        ep = TrackEpisode(np.zeros((0,), np.uint8), np.zeros((0, 3)), np.zeros((0, cfg.len_traj_pred, 2)),
                          np.zeros((0, len(targets))), np.zeros((0, len(targets)), bool), images, targets)
        drv.reset(ep)
        robot = RobotSim(grid, robot_cfg, start, np.random.default_rng([int(cfg.seed), k]))
        frames, poses, acts, steps, passed = [], [], [], [], []
        dwell = cfg.dwell_frames
        for _ in range(cfg.max_episode_frames):
            if total >= cfg.num_frames:
                break
            pose = robot.pose
            rgb = renderer.render_pose(*pose).rgb
            wp, st, ps = expert_labels(grid, robot_cfg, path, targets, pose, cfg)
            frames.append(rgb)
            poses.append(pose)
            acts.append(wp)
            steps.append(st)
            passed.append(ps)
            total += 1
            if on_progress is not None:
                on_progress(total, cfg.num_frames)
            remaining = math.hypot(path[-1, 0] - pose[0], path[-1, 1] - pose[1])
            if remaining < cfg.goal_tolerance:
                if dwell == 0:
                    break
                dwell -= 1
                robot.step(0.0, 0.0)
                continue
            v, w, _ = expert_command(path, pose, grid, robot_cfg, cfg.lookahead, cfg.turn_speed, cfg.arc_room_m)
            v = min(v, remaining / robot_cfg.dt)
            cmd = drv.command(rgb, pose, (v, w))
            if cmd is None:
                break
            robot.step(*cmd)
            if len(poses) >= cfg.stuck_frames and math.hypot(
                    poses[-cfg.stuck_frames][0] - robot.pose[0], poses[-cfg.stuck_frames][1] - robot.pose[1]) < 0.05:
                break  # stuck (against a corner, or turning on the spot): more of these frames teach nothing
        ep.frames, ep.poses = np.stack(frames), np.array(poses, dtype=np.float64)
        ep.actions, ep.target_steps, ep.target_passed = np.stack(acts), np.stack(steps), np.stack(passed)
        out.append(ep)
        k += 1
    return out
