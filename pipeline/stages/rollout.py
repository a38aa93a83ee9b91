"""``rollout``: the closed loop in the simulator, one run per episode following its target image sequence.

Per episode: the robot starts at the episode's start pose; every 0.5 s step renders the observation at the
true pose, runs :class:`pipeline.vnm.navigate.Navigator` (closest-node localisation, DDPM waypoints, MPPI) and
applies (v, w) with :class:`pipeline.sim.robot.RobotSim`, until the robot is within the success radius of the
goal (``success_rule=reach``, the paper's "reaches the goal within a specified distance within 500 steps": the
simulator ends the episode), the navigator's goal-reached rule fires (the robot stops) or ``max_steps``.
With ``success_rule=stop`` the episode runs until the navigator stops or ``max_steps`` and succeeds when the final
position is within the radius (a stricter, Habitat-style rule: the robot must also know it arrived). SPL =
success x geodesic / max(geodesic, path length). An episode without usable targets is a recorded failure.
The navigation loop runs torch single-threaded: its tensors are tiny and a second thread makes each control step
about 4x slower on the 2-core CPU (``tools/bench_vnm.py --threads 1`` vs ``2``). Episodes run ``lanes`` at a time
(:func:`run_episodes`): the diffusion sampling, most of a control step, runs for all lanes in one network batch
(8 lanes: 3x less time per episode step, ``tools/bench_vnm.py --lanes``).

Output ``rollout.mcap``: ``/rollout/steps`` (RolloutStep per step), ``/rollout/outcome`` (RolloutOutcome per
episode), ``/rollout/observation`` and ``/rollout/subgoal`` (jpeg, frame ids ``episode/<i>`` and
``episode/<i>/subgoal``), ``/rollout/summary`` (success rate, mean SPL); with ``method=gsplatvnm-replan`` also
``/rollout/relocalization`` (PoseEstimate: each re-localisation in the splat, scored against the true pose) and
``/rollout/replan`` (Plan: the new path, splat frame). Wall-clock times (control-step time) only go to the log:
artefacts are deterministic.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from pipeline.artefacts import episodes as episodes_art
from pipeline.artefacts import targets as targets_art
from pipeline.artefacts.camera import write_calibration
from pipeline.artefacts.rollout import TOPICS, write_summary
from pipeline.artefacts.scene import load_scene, scene_name, success_radius
from pipeline.config import FIXED, check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import ConfigError
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapWriter, seconds_to_ns, timestamp
from pipeline.io.schemas import pb
from pipeline.methods import get_method
from pipeline.stages.common import GRID_RESOLUTION, CameraFields, scene_grid

if TYPE_CHECKING:
    from pipeline.artefacts.targets import TargetSequence
    from pipeline.artefacts.vnm import LoadedVnm
    from pipeline.nav.replan import ReplanConfig, Replanner
    from pipeline.sim.occupancy import OccupancyGrid
    from pipeline.sim.render import Renderer
    from pipeline.sim.robot import RobotConfig
    from pipeline.vnm.navigate import NavigatorConfig


def _navigator() -> NavigatorConfig:
    from pipeline.vnm.navigate import simulator_navigator

    return simulator_navigator()


def _robot() -> RobotConfig:
    from pipeline.sim.robot import RobotConfig

    return RobotConfig()


def _replan() -> ReplanConfig:
    from pipeline.nav.replan import ReplanConfig

    return ReplanConfig()




@dataclass(frozen=True)
class RolloutConfig(CameraFields):
    """Args:
    method: the targets' method (set the global ``method``: it must match theirs). ``gsplatvnm-replan``
        follows the gsplatvnm targets and re-plans when stuck (:mod:`pipeline.nav.replan`): it also needs the
        splat, the DB, the localize and plan artefacts (their settings are reused), and the SfM alignment, only
        to score each re-localisation against the truth.
    navigator: the navigation loop (:class:`pipeline.vnm.navigate.NavigatorConfig`, MPPI in ``navigator.mppi``).
        Two settings differ from NoMaD's: ``radius`` 1 (NoMaD: 4): the robot moves at most 0.125 m per step and
        targets are 0.5 m apart, so the closest node cannot really move more than one node per step; a wider
        window lets a noisy distance head jump ahead (and stop early) or back to the start (oracle targets,
        success_rule=reach: 7/10 vs 5/10 on tiny and on small, datasets/checkpoints/README.md);
        ``lost_threshold`` 100, above the distance head's label range (0-20 steps): off. With the
        tracking-drive checkpoint a target out of view (a start facing away) is 12-20 steps away by its
        labels, the old threshold of 15 fired, and the global re-localisation jumped to far nodes in every
        failed episode of val-0 and val-2 (tracking benchmark, datasets/results/tracking-2026-12-17).
        ``advance_min_m`` 0.25 lowered val SR from 0.70 to 0.42 (datasets/results/dagger-2026-12-17), and with
        the shipped checkpoint reached 112 of 120 val runs against 115 (datasets/results/navloop-stops-2026-12-18);
        the stop rules (``stop_radius_m``, ``stop_hold``) measured there stay off too, and so does the odometry
        progress filter (``localizer`` odometry: 32/40 against 36/40 on val-corridor, seed 0). Set per
        episode by the stage: ``seed`` and ``mppi.seed`` (from ``seed``), ``metres_per_unit`` (the vnm
        input's), ``waypoint_dt`` and ``mppi.dt`` (the 0.5 s control period).
    robot: the simulated robot (:class:`pipeline.sim.robot.RobotConfig`); its radius also inflates the
        traversability grid the robot moves on.
    replan: gsplatvnm-replan: when to re-plan (:class:`pipeline.nav.replan.ReplanConfig`).
    localization: vnm (the distance head picks the closest node, as deployed) | truth (a diagnostic for the
        world-frame targets of oracle / splat-oracle: the closest node is the target nearest the robot's true
        position and the subgoal the one after it, so that the action head is measured alone).
    align_start_deg: when the faced target (``align_ahead_m``) lies more than this many degrees off the start
        heading, the robot first turns in place to face it (at the robot's top turn rate; these steps count
        towards ``max_steps``), as a planner's rotation shim does before handing over to its path follower;
        0: off (the paper's loop). The heading comes from the start pose the targets were made from: the true
        start (oracle, splat-oracle) or the localised one against the plan (gsplatvnm, gsplatvnm-replan); itg /
        no-itg have no metric start and never turn first. 90 against 0 was chosen on val with the 15k
        checkpoint: 116 of 120 val runs against 110 (datasets/results/long-training-2026-12-18). The default
        45 with ``align_ahead_m`` 1.0 was chosen on val and val-wide with the shipped checkpoint, against 90 and
        0: 234 of 240 runs against 231 (6 / 3 discordant, p = 0.51: noise), node +-1 0.94-0.99 against
        0.79-0.95 on val and 0.82-0.91 against 0.78-0.85 on val-wide (datasets/results/val-wide-2026-12-18).
    align_ahead_m: the point the start turn faces: the first target at least this far (m) from the start (the
        last target when none is); 0: the first target. The first target can lie beside the start (0.5 m
        spacing, the path bending away behind it), so that facing it does not face the path.
    max_steps: control steps (0.5 s each) before an episode is abandoned (paper: 500).
    success_radius: success radius around the goal (m); None: 1.0 m on env `large`, else 0.5 m.
    success_rule: reach (success as soon as the robot is within the radius; the episode ends there) or stop
        (success if the position where the navigator stopped, or the last one, is within the radius).
    grid_resolution: cell size (m) of the traversability grid.
    seed: seed of the diffusion sampling, MPPI and odometry noise (per episode offsets).
    lanes: episodes run together, their waypoints sampled in one network batch of this many lanes (padded
        when fewer run). An episode's result depends on this number (the batch shape changes the float
        rounding) but not on the other episodes; 1 runs them one by one. ``tools/bench_vnm.py --lanes``.
    """

    method: str = "gsplatvnm"
    navigator: NavigatorConfig = field(
        default_factory=_navigator,
        metadata={FIXED: ("seed", "metres_per_unit", "waypoint_dt", "mppi.seed", "mppi.dt")})
    robot: RobotConfig = field(default_factory=_robot)
    replan: ReplanConfig = field(default_factory=_replan)
    localization: Literal["vnm", "truth"] = "vnm"
    align_start_deg: float = 45.0
    align_ahead_m: float = 1.0
    max_steps: int = 500
    success_radius: float | None = None
    success_rule: Literal["reach", "stop"] = "reach"
    grid_resolution: float = GRID_RESOLUTION
    seed: int = 0
    lanes: int = 8

    def __post_init__(self) -> None:
        get_method(self.method)  # raises, naming the known methods
        nav, mppi = self.navigator, self.navigator.mppi
        check_range("rollout", "lanes", self.lanes, 1, 1024)
        check_range("rollout", "replan.patience", self.replan.patience, 0, 1_000_000)
        check_range("rollout", "replan.max_replans", self.replan.max_replans, 0, 1000)
        check_range("rollout", "navigator.advance_min_m", nav.advance_min_m, 0.0, 100.0)
        check_range("rollout", "navigator.subgoal_offset", nav.subgoal_offset, 0, 100)
        check_range("rollout", "max_steps", self.max_steps, 1, 1_000_000)
        check_range("rollout", "align_start_deg", self.align_start_deg, 0.0, 180.0)
        check_range("rollout", "align_ahead_m", self.align_ahead_m, 0.0, 100.0)
        if self.success_radius is not None:
            check_range("rollout", "success_radius", self.success_radius, 0.01, 100.0)
        check_range("rollout", "robot.radius", self.robot.radius, 0.01, 1.0)
        check_range("rollout", "navigator.num_samples", nav.num_samples, 1, 256)
        check_range("rollout", "navigator.radius", nav.radius, 0, 10_000)
        if nav.back_radius is not None:
            check_range("rollout", "navigator.back_radius", nav.back_radius, 0, 10_000)
        check_range("rollout", "navigator.filter_spacing_m", nav.filter_spacing_m, 0.01, 100.0)
        check_range("rollout", "navigator.filter_cells", nav.filter_cells, 1, 64)
        check_range("rollout", "navigator.filter_cap", nav.filter_cap, 0.1, 1000.0)
        check_range("rollout", "navigator.filter_tau", nav.filter_tau, 0.01, 1000.0)
        check_range("rollout", "navigator.filter_motion_var", nav.filter_motion_var, 0.0, 100.0)
        check_range("rollout", "navigator.reach_patience", nav.reach_patience, 1, 10_000)
        check_range("rollout", "navigator.lost_patience", nav.lost_patience, 1, 10_000)
        check_range("rollout", "navigator.mppi.num_samples", mppi.num_samples, 2, 1_000_000)
        check_range("rollout", "navigator.mppi.horizon", mppi.horizon, 1, 1000)
        check_range("rollout", "navigator.mppi.lambda_", mppi.lambda_, 1e-9, 1e9)
        if nav.crop_aspect is not None:
            check_range("rollout", "navigator.crop_aspect", nav.crop_aspect, 0.1, 10.0)


def spl(success: bool, geodesic: float, path_length: float) -> float:
    """Success weighted by path length: S l / max(l, p) (Anderson et al. 2018); 0 when l is not finite."""
    if not success or not math.isfinite(geodesic) or geodesic <= 0:
        return 0.0
    return float(geodesic / max(geodesic, path_length))


@dataclass(frozen=True)
class EpisodeResult:
    """Outcome of one closed-loop episode (also written as RolloutOutcome)."""

    episode: int
    success: bool
    steps: int
    path_length_m: float
    geodesic_m: float
    final_distance_m: float
    min_distance_m: float
    spl: float
    reason: str
    seconds: float  # wall clock (not written to the artefact)
    control_ms: float  # mean wall-clock ms of Navigator.step (VNM + MPPI), not written


def navigator_config(cfg: RolloutConfig, vnm: LoadedVnm, episode: int) -> NavigatorConfig:
    """The navigation-loop settings of ``cfg`` for one episode (its diffusion and MPPI seeds, the model's scale)."""
    from pipeline.vnm.navigate import episode_navigator

    return episode_navigator(cfg.navigator, vnm.metres_per_unit, cfg.seed, episode)


@dataclass
class Recovery:
    """The gsplatvnm-replan recovery of :func:`run_episodes`: when to re-plan and how.

    Attributes:
        replanner: builds the new targets (splat frame).
        cfg: patience and the re-plan budget per episode.
        to_world: splat-frame planar pose (3,) -> world pose (3,) by the SfM alignment, only to score each
            re-localisation against the truth (the navigation never sees it).
        method: the method name written in the ``/rollout/replan`` records.
    """

    replanner: Replanner
    cfg: ReplanConfig
    to_world: Callable[[NDArray[np.float64]], NDArray[np.float64]]
    method: str = "gsplatvnm-replan"
    count: int = 0
    seconds: float = 0.0  # wall clock, for the log only

    def run(self, lane: _Lane, obs: NDArray[np.uint8], pose: Sequence[float], t: int, seed: int,
            radius: float) -> None:
        """Re-localise ``obs``, re-plan and hand the new targets to the lane's navigator (when a path exists)."""
        from pipeline.nav.posesearch import pose_error

        c0 = time.perf_counter()
        rp = self.replanner.replan(lane.index, obs, seed)
        self.seconds += time.perf_counter() - c0
        self.count += 1
        est = rp.estimate
        world = self.to_world(np.array([est.x, est.y, est.yaw]))
        pos_err, yaw_err = pose_error([float(v) for v in world], (pose[0], pose[1], pose[2]))
        i = lane.index
        lane.buf.append(("/rollout/relocalization", pb.PoseEstimate(
            timestamp=timestamp(t), episode=i, role="replan", estimate=pb.Pose2D(x=est.x, y=est.y, yaw=est.yaw),
            truth=pb.Pose2D(x=pose[0], y=pose[1], yaw=pose[2]), loss=est.loss, confidence=est.confidence,
            position_error_m=pos_err, yaw_error_deg=yaw_err, trials=est.trials,
            pe_success=bool(pos_err <= radius and yaw_err <= 30.0)), t))
        poses = rp.poses
        length = float(np.sum(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1))) if len(poses) > 1 else 0.0
        lane.buf.append(("/rollout/replan", pb.Plan(
            timestamp=timestamp(t), episode=i, ok=rp.ok, reason=rp.reason, method=self.method, length_m=length,
            poses=[pb.Pose2D(x=float(x), y=float(y), yaw=float(a)) for x, y, a in poses]), t))
        if rp.ok:
            lane.nav.set_targets(rp.images)
            lane.images = rp.images


@dataclass
class _Lane:
    """One running episode of :func:`run_episodes`."""

    episode: Any
    nav: Any  # pipeline.vnm.navigate.Navigator
    robot: Any  # pipeline.sim.robot.RobotSim
    goal: NDArray[np.float64]
    t_base: float
    t0: float
    dist: float
    closest: float
    buf: list[tuple[str, Any, int]] = field(default_factory=list)
    length: float = 0.0
    ctl: float = 0.0
    ticks: int = 0
    reached_by_navigator: bool = False
    images: Any = None  # the target images followed now (replaced by a re-plan)
    monitor: Any = None  # pipeline.nav.replan.StallMonitor (gsplatvnm-replan)
    nodes: Any = None  # (N, 2) world positions of the target nodes (localization=truth)
    last_odom: Any = None  # the odometry pose of the previous tick
    align: float = 0.0  # turn (rad) still to make in place before the navigation loop starts (align_start_deg)

    @property
    def index(self) -> int:
        """The episode's index."""
        return int(self.episode.index)


def run_episodes(
    w: McapWriter,
    episodes: Sequence[Any],
    targets: Mapping[int, TargetSequence | None],
    vnm: LoadedVnm,
    renderer: Renderer,
    grid: OccupancyGrid,
    cfg: RolloutConfig,
    radius: float,
    method: str,
    on_done: Callable[[EpisodeResult], None] | None = None,
    recovery: Recovery | None = None,
    start_turns: Mapping[int, float] | None = None,
) -> list[EpisodeResult]:
    """Run episodes in closed loop, ``cfg.lanes`` at a time, and write their steps, images and outcomes.

    Every control tick renders each running episode's observation at its true pose and localises it
    (:meth:`Navigator.begin`), samples the waypoints of all lanes in one network batch
    (:func:`pipeline.vnm.navigate.sample_lanes`, padded to ``cfg.lanes`` rows), then ends each lane's tick
    (:meth:`Navigator.finish`) and moves its robot. A lane whose episode ends takes the next episode. An
    episode's result depends on the lane count (the batch shape) but not on the other episodes.
    Messages are buffered per episode and written in the order of ``episodes`` (each episode's steps, then
    its outcome), as a one-lane run writes them.

    Args:
        w: the rollout MCAP writer.
        episodes: ``gsplatvnm.Episode`` messages.
        targets: target sequence per episode index (missing, None or ok=False: a recorded failure).
        vnm: the model and its waypoint scale.
        renderer: simulator renderer (the robot's camera).
        grid: traversability grid (inflated by the robot radius).
        cfg: rollout settings.
        radius: success radius (m).
        method: the targets' method name (for the outcome records).
        on_done: called with each result once written (progress).
        recovery: re-plan when stuck (gsplatvnm-replan): each re-plan writes ``/rollout/relocalization``
            (the pose search's estimate, scored against the true pose) and ``/rollout/replan`` (the new plan).
        start_turns: per episode index, the turn (rad, left positive) to make in place before the navigation
            loop (:func:`start_turns`); missing: none.

    Returns:
        The results, in the order of ``episodes``.
    """
    import torch

    from pipeline.sim.robot import RobotSim
    from pipeline.vnm.navigate import Navigator, sample_lanes

    block = max(1000.0, math.ceil((cfg.max_steps + 1) * 0.5 / 1000.0) * 1000.0)
    reach = cfg.success_rule == "reach"
    order = [int(ep.index) for ep in episodes]
    finished: dict[int, tuple[EpisodeResult, list[tuple[str, Any, int]]]] = {}
    results: list[EpisodeResult] = []

    def record(ep: Any, buf: list[tuple[str, Any, int]], t0: float, success: bool, steps: int, length: float,
               final: float, closest: float, reason: str, ctl_ms: float, end: tuple[float, float, float]) -> None:
        i = int(ep.index)
        res = EpisodeResult(i, success, steps, length, float(ep.geodesic_m), final, closest,
                            spl(success, float(ep.geodesic_m), length), reason, time.perf_counter() - t0, ctl_ms)
        t = seconds_to_ns(i * block)
        # Foxglove-native: the driven path and the episode (start and goal arrows, the path) for its 3D panel.
        traj = np.array([[m.pose_gt.x, m.pose_gt.y, m.pose_gt.yaw] for topic, m, _ in buf if topic == "/rollout/steps"]
                        + [list(end)], dtype=np.float64).reshape(-1, 3)  # the steps' poses, then where it ended
        goal = (float(ep.goal.x), float(ep.goal.y), float(ep.goal.yaw))
        start = (float(ep.start.x), float(ep.start.y), float(ep.start.yaw))
        buf.append(("/rollout/path", fx.poses_in_frame(traj, t, "world"), t))
        buf.append(("/rollout/scene", fx.episode_scene(f"episode/{i}", t, start, goal,
                                                       [(traj[:, :2], fx.PATH_COLOR)]), t))
        buf.append(("/rollout/outcome", pb.RolloutOutcome(
            timestamp=timestamp(t), episode=i, method=method, success=res.success, steps=res.steps,
            path_length_m=res.path_length_m, geodesic_m=res.geodesic_m, final_distance_m=res.final_distance_m,
            min_distance_m=res.min_distance_m, spl=res.spl, reason=res.reason, sim_time_s=0.5 * res.steps,
            final_pose=pb.Pose2D(x=end[0], y=end[1], yaw=end[2])), t))
        finished[i] = (res, buf)
        while len(results) < len(order) and order[len(results)] in finished:  # write in episode order
            done, msgs = finished.pop(order[len(results)])
            for topic, msg, log_t in msgs:
                w.write(topic, msg, log_t)
            results.append(done)
            if on_done is not None:
                on_done(done)

    def retire(lane: _Lane) -> None:
        x, y, yaw = lane.robot.pose
        success = lane.dist <= radius
        if lane.reached_by_navigator:
            reason = "navigator: goal reached"
            if not success:
                reason = f"navigator stopped {lane.dist:.2f} m from the goal (radius {radius} m)"
        else:
            reason = f"max_steps ({cfg.max_steps}) without reaching"
        if reach and success:
            reason = f"reached: within {radius} m of the goal"
        if lane.monitor is not None and lane.monitor.replans:
            reason += f" (after {lane.monitor.replans} re-plans)"
        record(lane.episode, lane.buf, lane.t0, success, lane.ticks, lane.length, lane.dist, lane.closest, reason,
               1000.0 * lane.ctl / max(1, lane.ticks), (float(x), float(y), float(yaw)))

    def log_tick(lane: _Lane, pose: Any, odom: Any, obs: Any, subgoal: int, **step: Any) -> int:
        """Buffer one tick's step record, observation and subgoal image; returns its log time (ns)."""
        t = seconds_to_ns(lane.t_base + lane.ticks * 0.5)
        i = lane.index
        lane.buf.append(("/rollout/steps", pb.RolloutStep(
            timestamp=timestamp(t), episode=i, step=lane.ticks,
            pose_gt=pb.Pose2D(x=pose[0], y=pose[1], yaw=pose[2]),
            odom=pb.Pose2D(x=odom[0], y=odom[1], yaw=odom[2]), subgoal=subgoal, **step), t))
        lane.buf.append(("/rollout/observation",
                         fx.compressed_image(fx.encode_jpeg(obs, 90), "jpeg", t, f"episode/{i}"), t))
        lane.buf.append(("/rollout/subgoal", fx.compressed_image(fx.encode_jpeg(lane.images[subgoal], 90), "jpeg", t,
                                                                 f"episode/{i}/subgoal"), t))
        return t

    def turn_step(lane: _Lane) -> None:
        """One tick of the in-place turn before the navigation loop: no network call; the step is logged with
        the first target as its subgoal."""
        pose, odom = lane.robot.pose, lane.robot.odom
        w_max = cfg.robot.w_max
        w_cmd = float(np.clip(lane.align / 0.5, -w_max, w_max))
        log_tick(lane, pose, odom, renderer.render_pose(*pose).rgb, 0, v=0.0, w=w_cmd, closest_node=0)
        lane.ticks += 1
        lane.robot.step(0.0, w_cmd)
        lane.align = 0.0 if abs(lane.align - w_cmd * 0.5) < 1e-9 else lane.align - w_cmd * 0.5

    queue = deque(episodes)

    def next_lane() -> _Lane | None:
        while queue:
            ep = queue.popleft()
            i = int(ep.index)
            t0 = time.perf_counter()
            start = (float(ep.start.x), float(ep.start.y), float(ep.start.yaw))
            goal = np.array([ep.goal.x, ep.goal.y], dtype=np.float64)
            start_dist = float(np.hypot(*(np.array(start[:2]) - goal)))
            tg = targets.get(i)
            if tg is None or not tg.ok:
                why = "no target sequence" if tg is None else (tg.reason or "empty target sequence")
                record(ep, [], t0, False, 0, 0.0, start_dist, start_dist, f"targets: {why}", 0.0, start)
                continue
            nav = Navigator(vnm.model, tg.images, navigator_config(cfg, vnm, i))
            robot = RobotSim(grid, cfg.robot, start, np.random.default_rng([cfg.seed, i]))
            monitor = None
            if recovery is not None:
                from pipeline.nav.replan import StallMonitor

                monitor = StallMonitor(recovery.cfg)
            nodes = np.concatenate([tg.poses[:, :2], goal[None]]) if cfg.localization == "truth" else None
            return _Lane(ep, nav, robot, goal, i * block, t0, start_dist, start_dist, images=tg.images,
                         monitor=monitor, nodes=nodes, align=(start_turns or {}).get(i, 0.0))
        return None

    n_lanes = cfg.lanes
    slots: list[_Lane | None] = [next_lane() for _ in range(n_lanes)]
    while True:
        for s in range(n_lanes):  # retire the episodes that ended, refill their lanes
            lane = slots[s]
            while lane is not None and (lane.reached_by_navigator or lane.ticks >= cfg.max_steps
                                        or (reach and lane.dist <= radius)):
                retire(lane)  # the simulator ends an episode on arrival (reach), the navigator on its claim
                lane = slots[s] = next_lane()
        live = [lane for lane in slots if lane is not None]
        if not live:
            break
        turning = [lane for lane in live if lane.align != 0.0]  # turning in place first (align_start_deg)
        for lane in turning:
            turn_step(lane)
        live = [lane for lane in live if lane not in turning]  # one tick each: the step limit is checked above
        if not live:
            continue
        begun = []
        for lane in live:
            pose, odom = lane.robot.pose, lane.robot.odom
            obs = renderer.render_pose(*pose).rgb
            c0 = time.perf_counter()
            closest = None
            if lane.nodes is not None:  # localization=truth: the target nearest the true position
                closest = int(np.argmin(np.linalg.norm(lane.nodes - np.array(pose[:2]), axis=1)))
            moved = 0.0 if lane.last_odom is None else float(np.hypot(odom[0] - lane.last_odom[0],
                                                                         odom[1] - lane.last_odom[1]))
            lane.last_odom = odom
            begun.append((pose, odom, obs, lane.nav.begin(obs, closest, moved)))
            lane.ctl += time.perf_counter() - c0
        c0 = time.perf_counter()
        pad = n_lanes - len(live)  # a fixed batch shape: a lane's numbers do not depend on how many are live
        conds = torch.stack([b[3].cond for b in begun] + [begun[-1][3].cond] * pad)
        seeds = [b[3].seed for b in begun] + [begun[-1][3].seed] * pad
        samples = sample_lanes(vnm.model, live[0].nav.scheduler, conds, seeds, cfg.navigator.num_samples,
                               vnm.metres_per_unit)
        share = (time.perf_counter() - c0) / len(live)
        for j, (lane, (pose, odom, obs, tick)) in enumerate(zip(live, begun, strict=True)):
            c0 = time.perf_counter()
            out = lane.nav.finish(tick, samples[j])
            lane.ctl += time.perf_counter() - c0 + share
            i = lane.index
            t = log_tick(lane, pose, odom, obs, out.subgoal_idx,
                         v=0.0 if out.reached else out.v, w=0.0 if out.reached else out.w,
                         waypoints=[float(v) for v in out.waypoints.reshape(-1)], closest_node=out.closest_node,
                         distances=[float(d) for d in out.distances], reached=out.reached, lost=out.lost)
            lane.ticks += 1
            if out.reached:
                lane.reached_by_navigator = True
                continue
            if recovery is not None and lane.monitor.update(out.closest_node, out.lost):
                recovery.run(lane, obs, pose, t, cfg.seed * 1_000_003 + i * 10_007 + lane.monitor.replans, radius)
            lane.length += lane.robot.step(out.v, out.w).moved
            lane.dist = float(np.hypot(*(np.array(lane.robot.pose[:2]) - lane.goal)))
            lane.closest = min(lane.closest, lane.dist)
    return results


def start_turns(episodes: Sequence[Any], targets: Mapping[int, TargetSequence | None],
                starts: Mapping[int, tuple[float, float, float]], min_deg: float,
                ahead_m: float = 0.0) -> dict[int, float]:
    """The in-place turn (rad, left positive) that faces each episode's first target at least ``ahead_m`` from
    its start pose (the last target when none is that far; 0: the first target).

    Args:
        episodes: ``gsplatvnm.Episode`` messages.
        targets: target sequences by episode index (poses in the frame of ``starts``).
        starts: the start pose per episode index, in the targets' frame (the truth, or the localised estimate).
        min_deg: only turns larger than this many degrees are made (<= 0: none).
        ahead_m: the least distance of the faced target from the start (m).

    Returns:
        ``{episode index: turn}`` for the episodes that turn first.
    """
    from pipeline.nav.astar import aim_point, facing_turn

    out = {}
    for ep in episodes:
        i = int(ep.index)
        tg, st = targets.get(i), starts.get(i)
        if min_deg <= 0.0 or tg is None or not tg.ok or not len(tg.poses) or st is None:
            continue
        turn = facing_turn(st, aim_point(st, tg.poses, ahead_m))
        if abs(math.degrees(turn)) > min_deg:
            out[i] = turn
    return out


def _deps(cfg: RolloutConfig) -> dict[str, Dep]:
    deps = {"scene": Dep("scene"), "episodes": Dep("episodes"), "targets": Dep("targets"), "vnm": Dep("vnm")}
    if get_method(cfg.method).replans:
        deps.update({name: Dep(name) for name in ("splat", "explore", "localize", "plan", "sfm")})
    return deps


def _recovery(ctx: StageContext, cfg: RolloutConfig, targets: Mapping[int, TargetSequence]) -> Recovery:
    """The gsplatvnm-replan recovery over this rollout's splat, with the localize and plan stages' settings."""
    from pipeline.artefacts import recorded_config
    from pipeline.artefacts.explore import read_explore
    from pipeline.artefacts.localize import read_estimates
    from pipeline.artefacts.plan import clearance_map
    from pipeline.artefacts.sfm import world_from_splat
    from pipeline.artefacts.splat import load_splat, pose_searcher, splat_camera, splat_cameras
    from pipeline.geometry import matrix_to_pose2d, to_metric
    from pipeline.nav.astar import PlannerConfig, plan_path
    from pipeline.nav.clearance import ClearanceConfig
    from pipeline.nav.posesearch import PoseSearchConfig
    from pipeline.nav.replan import Replanner

    # the localize and plan stages' own settings, as their artefacts recorded them
    lcfg = recorded_config(ctx.input("localize"), search=PoseSearchConfig)
    plcfg = recorded_config(ctx.input("plan"), clearance=ClearanceConfig, planner=PlannerConfig)
    with ctx.open_input("explore") as r:
        ex = read_explore(r)
    with ctx.open_input("localize") as r:
        est = read_estimates(r)
    with ctx.open_input("splat") as r:
        model = load_splat(r)
        searcher = pose_searcher(r, ex, lcfg, model=model)
        _, T_db = splat_cameras(r)
        cam = splat_camera(r, width=cfg.width)  # the targets stage's camera (the robot's resolution)
    with ctx.open_input("sfm") as r:
        W_from_S = world_from_splat(r)
    cmap = clearance_map(model, T_db, [(m.estimate.x, m.estimate.y) for m in est.values()], plcfg)
    pcfg = plcfg.planner
    goals = {e: np.array([m.estimate.x, m.estimate.y, m.estimate.yaw]) for (e, role), m in est.items()
             if role == "goal"}

    def plan(start: NDArray[np.float64], goal: NDArray[np.float64]) -> NDArray[np.float64]:
        return plan_path(cmap, (float(start[0]), float(start[1]), float(start[2])),
                         (float(goal[0]), float(goal[1]), float(goal[2])), pcfg).poses

    def to_world(q: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(matrix_to_pose2d(to_metric(W_from_S, searcher.cam.rig.T_world_cam(q[None])[0])))

    replanner = Replanner(localize=lambda rgb, seed: searcher.search(rgb, seed),
                          plan=plan, render=lambda poses: cam.render(model, poses), goals=goals,
                          goal_images={e: t.images[-1] for e, t in targets.items() if t.ok})
    return Recovery(replanner, cfg.replan, to_world)


@stage("rollout", config=RolloutConfig, deps=_deps, topics=TOPICS,
       code=("pipeline.vnm", "pipeline.sim"), libs=("numpy", "torch", "open3d", "pillow"),
       description="closed-loop NoMaD + MPPI rollouts in the simulator following the target sequences")
def rollout_stage(ctx: StageContext, cfg: RolloutConfig) -> None:
    from pipeline.artefacts.localize import read_estimates
    from pipeline.artefacts.vnm import load_vnm
    from pipeline.sim.render import Renderer
    from pipeline.vnm.threads import single_thread

    scene = load_scene(ctx.input("scene"))
    with ctx.input("scene").open() as r:
        env_name = scene_name(r)
    with ctx.open_input("episodes") as r:
        episodes = episodes_art.read_episodes(r)
    with ctx.open_input("targets") as r:
        targets = targets_art.read_targets(r)
        method = targets_art.read_info(r).method
        # gsplatvnm's localised starts (splat frame), for the turn before the loop (align_start_deg)
        localised = (read_estimates(r, "/targets/localization") if "/targets/localization" in r.topics else {})
    if method != cfg.method:
        raise ConfigError(f"rollout.method: {cfg.method!r}, but the targets are {method!r}'s: set the global "
                          f"`method` (-p method={method}) so that both agree")
    vnm = load_vnm(ctx.input("vnm"))
    grid = scene_grid(scene, cfg.robot.radius, cfg.grid_resolution)
    renderer = Renderer(scene, cfg.camera())
    radius = success_radius(env_name, cfg.success_radius)
    if cfg.localization == "truth" and not get_method(method).world_targets:
        raise ConfigError(f"rollout.localization=truth: needs targets at world poses (method oracle or "
                          f"splat-oracle), not {method}")
    recovery = _recovery(ctx, cfg, targets) if get_method(method).replans else None
    turns: dict[int, float] = {}
    if cfg.align_start_deg > 0.0:
        if get_method(method).world_targets:
            starts = {int(e.index): (float(e.start.x), float(e.start.y), float(e.start.yaw)) for e in episodes}
        else:  # the localised start, where the method knows one
            starts = {e: (m.estimate.x, m.estimate.y, m.estimate.yaw) for (e, role), m in localised.items()
                      if role == "start"}
        turns = start_turns(episodes, targets, starts, cfg.align_start_deg, cfg.align_ahead_m)
    with single_thread(), ctx.writer() as w, ctx.progress(len(episodes), f"rollout ({method or 'targets'})") as advance:
        write_calibration(w, renderer.K, cfg.width, cfg.height)
        results = run_episodes(w, episodes, {int(ep.index): targets.get(int(ep.index)) for ep in episodes}, vnm,
                               renderer, grid, cfg, radius, method, on_done=lambda _res: advance(),
                               recovery=recovery, start_turns=turns)
        n = max(1, len(results))
        ran = [r for r in results if r.steps > 0]
        summary = {
            "success_rate": sum(r.success for r in results) / n,
            "spl": sum(r.spl for r in results) / n,
            "episodes": float(len(results)),
            "success_radius_m": radius,
        }
        # Wall-clock times stay out of the artefact (deterministic outputs); they go to the log.
        control_ms = float(np.mean([r.control_ms for r in ran])) if ran else 0.0
        write_summary(w, summary, {"env": env_name, "method": method, "success_radius_m": radius,
                                   "success_rule": cfg.success_rule, "metres_per_unit": vnm.metres_per_unit})
    ctx.log(f"{env_name}/{method}: SR {summary['success_rate']:.2f}, SPL {summary['spl']:.2f} over "
            f"{len(results)} episodes, control step (VNM + MPPI) {control_ms:.0f} ms")
    if recovery is not None:
        ctx.log(f"{recovery.count} re-plans, {recovery.seconds / max(1, recovery.count):.1f} s each")

