"""NoMaD navigation loop over a target image sequence (topological map), independent of the simulator.

Each :meth:`Navigator.step` (one control tick):

1. push the observation into the context queue (the first frame fills the whole queue);
2. localise: predicted temporal distance from the observation to every target in a window around the last
   closest node (``radius`` nodes ahead and ``back_radius`` behind, ``radius`` by default as in NoMaD; all
   nodes after tracking was lost); closest = argmin (NoMaD), or the most likely node of an odometry-driven
   progress filter that takes the distances as its measurement (``localizer="odometry"``);
3. subgoal = closest node, or the next node once the closest is within ``close_threshold`` (VNT rule; set
   it to ``inf`` to always aim at the next node);
4. sample ``num_samples`` waypoint sets for the subgoal by DDPM, decode to metres in the robot frame and
   select one (the first, as VNT, or the medoid);
5. turn the waypoints into (v, w) with MPPI (or VNT's PD rule on one waypoint);
6. goal reached = localised at the last node with predicted distance < ``reach_threshold`` for
   ``reach_patience`` consecutive ticks; lost = minimum predicted distance > ``lost_threshold`` for
   ``lost_patience`` consecutive ticks, in which case the next tick re-localises over all nodes (reported
   so that the caller can also re-plan).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from numpy.typing import NDArray

from pipeline.geometry import waypoint_reach
from pipeline.vnm.diffusion import DDPMScheduler, naction_to_waypoints
from pipeline.vnm.errors import InputShapeError, VnmConfigError
from pipeline.vnm.images import preprocess
from pipeline.vnm.model import NoMaD
from pipeline.vnm.mppi import MPPI, MPPIConfig
from pipeline.vnm.progress import ProgressFilter, distance_weights


@dataclass(frozen=True)
class NavigatorConfig:
    """Navigation-loop parameters.

    Attributes:
        radius: localisation window half-width (nodes).
        back_radius: nodes behind the last closest node in the window; None: ``radius`` (NoMaD). A small
            value stops a noisy distance head from sending the robot back to the start of the sequence.
        close_threshold: advance the subgoal to the next node when the closest node's distance is below this.
        num_samples: diffusion samples per tick.
        selection: "first" (VNT), "medoid" (sample with the least summed distance to the others) or
            "consistent" (the sample closest to the previous tick's selected waypoints, carried into the current
            robot frame by the executed command and shifted one waypoint on: the robot keeps to one mode, e.g.
            one side of an obstacle, instead of switching between the diffusion's modes from tick to tick).
        metres_per_unit: metres per waypoint unit; for our own checkpoints use the training data's
            metric_waypoint_spacing x waypoint_spacing (sim at full speed: 0.25 m/s x 0.5 s = 0.125); the VNT
            deployment of the official nomad.pth uses MAX_V / RATE = 0.05.
        waypoint_dt: seconds between predicted waypoints (training-data frame period).
        controller: "mppi" or "pd" (VNT pd_controller on waypoint ``pd_waypoint``).
        pd_waypoint: waypoint index used by the PD rule.
        reach_threshold: predicted distance to the last node that counts as arrived.
        reach_patience: consecutive ticks at the goal needed for ``reached``.
        lost_threshold: minimum predicted distance above which a tick counts as lost.
        lost_patience: consecutive lost ticks before ``lost`` is reported and a global re-localisation runs.
        batch_nodes: targets encoded per forward pass (bounds memory during global re-localisation).
        crop_aspect: centre-crop aspect before resizing (must match training).
        advance_min_m: odometry gate: the closest node may move forward only after the robot has driven this
            far (m, by the odometry passed to :meth:`begin`) since it last moved forward; 0: off (NoMaD).
            Targets are 0.5 m apart and the robot drives at most 0.125 m a tick, but the window lets the
            closest node move a node (0.5 m) a tick, so a noisy distance head runs ahead of the robot.
        subgoal_offset: nodes beyond NoMaD's subgoal (the closest node, or the next one once the closest is
            within ``close_threshold``) that the action head is conditioned on; 0: NoMaD's rule. The distance
            window reaches far enough ahead to encode that node.
        stop_radius_m: a selected waypoint set that stays within this distance of the robot (m) is a stop.
            When the stopped subgoal is not the goal, later ticks condition the action head on at least the
            node after it (never more than ``radius + 1`` nodes past the closest node): the head stops where
            it believes it has reached its subgoal, while the distance head has not moved the closest node on.
            0: off (NoMaD). Measured on val and not adopted (datasets/results/navloop-stops-2026-12-18):
            36/40 against 36/40 on one seed.
        stop_hold: with ``stop_radius_m``, the robot also holds on a stop (v = w = 0, the MPPI plan cleared)
            instead of letting MPPI turn against a reference at the origin (turning in place costs it almost
            nothing, so the warm start's turn rate drifts and the robot spins away from the path). On val 34/40
            against 36/40: in a static scene the head keeps saying stop, and the robot stands still.
        search_threshold: look around when lost: once the smallest predicted distance in the window has stayed
            above this for ``search_patience`` ticks (no target in view: the robot overshot a corner or left the
            path), the robot turns in place at its top turn rate, in the direction of its last turn command, until
            a target comes back below the threshold or ``search_ticks`` ticks have passed (a full turn at
            w_max = 0.5 rad/s, 0.5 s ticks: 25); the action head's waypoints are not executed meanwhile. It then
            drives at least ``search_cooldown`` ticks before it looks around again. 0: off (NoMaD). Measured
            on val-wide-0..7 (seed 0, threshold 12) and not adopted: 37/40 against 38/40. It brought back a robot
            that had overshot a corner by a metre, but beyond ~1.5 m from the path no target reads below 12 from
            any heading (the labels stop at 20 steps, 2.5 m), and while it turns the window slides on the noise
            of far distances, so the closest node ran 8 nodes ahead of the robot (datasets/results/val-wide-2026-12-18).
        search_patience: ticks above ``search_threshold`` before the robot looks around.
        search_ticks: longest look-around (ticks).
        search_cooldown: ticks of driving after a look-around that found nothing before the next one.
        unstick_ticks: free a pinned robot: after this many consecutive pinned ticks (its own forward command of
            at least 0.05 m/s moved it, by the odometry passed to :meth:`begin`, less than ``unstick_moved_m``:
            pressed against a wall or a door frame, not sliding along one), it turns in place by
            ``unstick_turn_deg``, left first; each further attempt before it has driven ``unstick_reset`` free
            ticks turns twice as far the other way (60 left, then 120 right, to 60 right of where it started, ...).
            The robot cannot reverse, and NoMaD's head keeps pointing at the subgoal behind the obstacle. 0: off
            (NoMaD). Measured on val-wide-0..7 (seed 0) and not adopted: with 3 ticks and "pinned" as "moved less
            than a quarter of the command", 36/40 against 38/40, because it fired where the robot slid along a wall
            and the turns took it off its targets; with 6 ticks under 1 cm (the rule as it is now), 115/120 against
            114/120 (3 / 2, p = 1.0) on seeds 0-2: it freed the pinned runs, but node +-1 fell (0.69-0.90
            against 0.82-0.91; datasets/results/val-wide-2026-12-18).
        unstick_moved_m: odometry distance (m) under which a forward tick counts as pinned.
        unstick_turn_deg: the turn of the first attempt (deg).
        unstick_reset: unblocked ticks after which the attempts start over.
        localizer: how the closest node is chosen. "argmin" (NoMaD): the window's smallest predicted distance.
            "odometry": a progress filter along the sequence: a belief over the robot's position along the target
            path in cells of ``filter_cells`` per node, moved each tick by the odometry distance driven (the
            ``moved`` of :meth:`begin`, in nodes of ``filter_spacing_m``) and blurred in proportion to it
            (variance ``filter_motion_var`` nodes^2 per node driven); the window's predicted distances are its
            measurement, each target a weight ``exp((cap - min(d, cap)) / filter_tau)`` with cap
            ``filter_cap`` (a distance at or above the cap carries no information, as do targets outside the
            window), and the closest node is the most likely one. The window is centred on the node the moved
            belief holds most likely. Why: at a turn the next targets face away from where the robot looks, every
            distance reads 12-18, and the argmin jumps between the nodes before the turn while the robot drives
            past it (val-corridor); the filter carries the robot's progress through such stretches by
            odometry, as a temporal prior, and the distance head corrects it wherever it sees a target.
            Measured on val-corridor-0..7 (rollout seed 0) and not adopted: 32/40 against 36/40 (5 / 1
            discordant, p = 0.22), node +-1 0.43 against 0.56; with ``close_threshold`` 1000 (always aim at the
            node after the filter's) 27/40 (11 / 2, p = 0.02). At a door the action head, given the right
            subgoal, still turns the wrong way or not at all, and while it does the odometry carries the belief
            on down the corridor (datasets/results/progress-filter-2026-12-24). The window's nav-radius rule and
            the ``advance_min_m`` gate apply to both.
        filter_spacing_m: the targets' spacing along the path (m; the ``targets`` stage's ``spacing``).
        filter_cells: cells per node of the progress filter.
        filter_cap: predicted distance (steps) at and above which a target's measurement is uninformative.
        filter_tau: measurement temperature (steps): a target predicted ``filter_tau`` steps nearer than another
            is e times more likely.
        filter_motion_var: progress variance added per node driven (nodes^2).
        seed: seed of the diffusion sampling (tick t uses seed + t).
        mppi: MPPI parameters.
    """

    radius: int = 4
    back_radius: int | None = None
    close_threshold: float = 3.0
    num_samples: int = 8
    selection: str = "first"
    metres_per_unit: float = 0.125
    waypoint_dt: float = 0.5
    controller: str = "mppi"
    pd_waypoint: int = 2
    reach_threshold: float = 3.0
    reach_patience: int = 2
    lost_threshold: float = 15.0
    lost_patience: int = 5
    batch_nodes: int = 16
    crop_aspect: float | None = None
    advance_min_m: float = 0.0
    subgoal_offset: int = 0
    stop_radius_m: float = 0.0
    stop_hold: bool = False
    search_threshold: float = 0.0
    search_patience: int = 5
    search_ticks: int = 25
    search_cooldown: int = 20
    unstick_ticks: int = 0
    unstick_moved_m: float = 0.01
    unstick_turn_deg: float = 60.0
    unstick_reset: int = 10
    localizer: str = "argmin"
    filter_spacing_m: float = 0.5
    filter_cells: int = 4
    filter_cap: float = 10.0
    filter_tau: float = 3.0
    filter_motion_var: float = 0.25
    seed: int = 0
    mppi: MPPIConfig = field(default_factory=MPPIConfig)

    def __post_init__(self) -> None:
        """Raises:
        VnmConfigError: a field out of range (named).
        """
        if self.selection not in ("first", "medoid", "consistent"):
            raise VnmConfigError(
                f"NavigatorConfig.selection must be 'first', 'medoid' or 'consistent', got {self.selection!r}"
            )
        if self.controller not in ("mppi", "pd"):
            raise VnmConfigError(
                f"NavigatorConfig.controller must be 'mppi' or 'pd', got {self.controller!r}"
            )
        if self.radius < 0 or self.num_samples < 1 or self.batch_nodes < 1:
            raise VnmConfigError(
                "NavigatorConfig.radius >= 0, num_samples >= 1 and batch_nodes >= 1 required"
            )
        if self.back_radius is not None and self.back_radius < 0:
            raise VnmConfigError(f"NavigatorConfig.back_radius must be >= 0, got {self.back_radius}")
        if not self.advance_min_m >= 0:
            raise VnmConfigError(f"NavigatorConfig.advance_min_m must be >= 0, got {self.advance_min_m}")
        if self.subgoal_offset < 0:
            raise VnmConfigError(f"NavigatorConfig.subgoal_offset must be >= 0, got {self.subgoal_offset}")
        if not self.stop_radius_m >= 0:
            raise VnmConfigError(f"NavigatorConfig.stop_radius_m must be >= 0, got {self.stop_radius_m}")
        if self.reach_patience < 1 or self.lost_patience < 1:
            raise VnmConfigError("NavigatorConfig.reach_patience and lost_patience must be >= 1")
        if not self.search_threshold >= 0:
            raise VnmConfigError(f"NavigatorConfig.search_threshold must be >= 0, got {self.search_threshold}")
        if (self.unstick_ticks < 0 or self.unstick_reset < 1 or not 0 < self.unstick_turn_deg <= 180
                or not self.unstick_moved_m >= 0):
            raise VnmConfigError("NavigatorConfig.unstick_ticks >= 0, unstick_reset >= 1, unstick_moved_m >= 0 and "
                                 "unstick_turn_deg in (0, 180] required")
        if self.localizer not in ("argmin", "odometry"):
            raise VnmConfigError(f"NavigatorConfig.localizer must be 'argmin' or 'odometry', got {self.localizer!r}")
        if (not self.filter_spacing_m > 0 or self.filter_cells < 1 or not self.filter_tau > 0
                or not self.filter_cap > 0 or not self.filter_motion_var >= 0):
            raise VnmConfigError("NavigatorConfig.filter_spacing_m, filter_tau and filter_cap > 0, filter_cells >= 1 "
                                 "and filter_motion_var >= 0 required")
        if self.search_patience < 1 or self.search_ticks < 1 or self.search_cooldown < 0:
            raise VnmConfigError("NavigatorConfig.search_patience and search_ticks >= 1, search_cooldown >= 0 "
                                 "required")


SIM_STEP_S = 0.5
"""Our simulator's control period (s): the navigator's waypoint spacing in time and MPPI's step."""


def simulator_navigator() -> NavigatorConfig:
    """The closed loop's settings in our simulator (``rollout.navigator``'s default; chosen on val scenes): NoMaD's
    except a localisation window of 1 node (NoMaD: 4) and the tracking-lost rule off (threshold 100, above the
    distance head's 0-20 step labels); the reasons are in :class:`pipeline.stages.rollout.RolloutConfig`."""
    return NavigatorConfig(radius=1, lost_threshold=100.0)


def episode_navigator(nav: NavigatorConfig, metres_per_unit: float, seed: int, episode: int,
                      step_s: float = SIM_STEP_S) -> NavigatorConfig:
    """``nav`` for one episode: its diffusion and MPPI seeds (from ``seed`` and the episode index), the model's
    waypoint scale and the control period."""
    ep_seed = seed * 1_000_003 + episode * 10_007
    return replace(nav, metres_per_unit=metres_per_unit, waypoint_dt=step_s, seed=ep_seed,
                   mppi=replace(nav.mppi, dt=step_s, seed=ep_seed))


@dataclass(frozen=True)
class NavStep:
    """Result of one tick.

    Attributes:
        v: linear speed command (m/s).
        w: angular speed command (rad/s).
        waypoints: (8, 2) selected waypoints in the robot frame (m).
        samples: (num_samples, 8, 2) all sampled waypoint sets (m).
        closest_node: localised target index.
        subgoal_idx: target index used as the goal.
        distances: (W,) predicted temporal distances to targets window_start .. window_start + W - 1.
        window_start: first target index of the window.
        reached: goal-reached rule fired.
        lost: tracking-lost rule fired (a global re-localisation runs on the next tick).
        relocalized: this tick searched all targets.
    """

    v: float
    w: float
    waypoints: NDArray[np.float64]
    samples: NDArray[np.float64]
    closest_node: int
    subgoal_idx: int
    distances: NDArray[np.float64]
    window_start: int
    reached: bool
    lost: bool
    relocalized: bool


def pd_control(waypoint: NDArray[np.float64], dt: float, v_max: float, w_max: float) -> tuple[float, float]:
    """VNT ``pd_controller``: reach ``waypoint`` in ``dt`` seconds, clipped to the limits (no reversing).

    Args:
        waypoint: (2,) robot-frame target (m).
        dt: time to reach it (s).
        v_max: maximum linear speed.
        w_max: maximum angular speed.

    Returns:
        (v, w).
    """
    dx, dy = float(waypoint[0]), float(waypoint[1])
    if abs(dx) < 1e-8:
        v, w = 0.0, math.copysign(math.pi / (2 * dt), dy) if abs(dy) > 1e-8 else 0.0
    else:
        v, w = dx / dt, math.atan(dy / dx) / dt
    return float(np.clip(v, 0.0, v_max)), float(np.clip(w, -w_max, w_max))


class Navigator:
    """Stateful navigation loop; one :meth:`step` per observation."""

    def __init__(
        self,
        model: NoMaD,
        targets: NDArray[np.uint8],
        cfg: NavigatorConfig | None = None,
        start_node: int = 0,
    ) -> None:
        """Prepare the loop.

        Args:
            model: NoMaD (used in eval mode, no gradients).
            targets: (N, H, W, 3) uint8 RGB target sequence; the last image is the goal.
            cfg: loop parameters.
            start_node: initial closest node.

        Raises:
            InputShapeError: targets not (N, H, W, 3) uint8 with N >= 1.
            VnmConfigError: start_node out of range.
        """
        self.cfg = cfg or NavigatorConfig()
        self.model = model.eval()
        self.mcfg = model.config
        self.targets = self._encode_targets(targets, start_node)
        self.scheduler = DDPMScheduler(self.mcfg.num_diffusion_iters)
        self.mppi = MPPI(self.cfg.mppi)
        self.start_node = start_node
        self.reset(start_node)

    def _encode_targets(self, targets: NDArray[np.uint8], start_node: int) -> torch.Tensor:
        """Check a target sequence and encode it (frozen-trunk models: by the trunk, once; identity otherwise).

        Raises:
            InputShapeError: targets not (N, H, W, 3) uint8 with N >= 1.
            VnmConfigError: start_node out of range.
        """
        t = np.asarray(targets)
        if t.ndim != 4 or t.shape[-1] != 3 or t.dtype != np.uint8 or t.shape[0] < 1:
            raise InputShapeError(f"targets: expected uint8 (N, H, W, 3), got {t.dtype} {t.shape}")
        if not 0 <= start_node < t.shape[0]:
            raise VnmConfigError(f"start_node: {start_node} outside [0, {t.shape[0]})")
        with torch.inference_mode():
            return self.model.vision_encoder.features(preprocess(t, self.mcfg.image_size, self.cfg.crop_aspect))

    @property
    def num_nodes(self) -> int:
        """Number of targets."""
        return int(self.targets.shape[0])

    def reset(self, start_node: int | None = None) -> None:
        """Start a new episode (clears the context queue, counters and the MPPI warm start)."""
        self.closest = self.start_node if start_node is None else start_node
        self.progress = ProgressFilter(self.num_nodes, self.cfg.filter_cells, self.closest)
        self.queue: deque[torch.Tensor] = deque(maxlen=self.mcfg.context_size + 1)
        self.tokens: deque[torch.Tensor] = deque(maxlen=self.mcfg.context_size + 1)
        self.tick = 0
        self.reach_count = 0
        self.lost_count = 0
        self.relocalize_next = False
        self.travelled = 0.0  # odometry distance since the closest node last moved forward
        self.previous: tuple[NDArray[np.float64], float, float] | None = None  # last waypoints, executed (v, w)
        self.stop_floor = -1  # lowest subgoal node after the action head stopped (stop_radius_m); -1: none
        self._reset_recovery()
        self.mppi.reset()

    def _reset_recovery(self) -> None:
        """Clear the state of the two in-place-turn rules (unstick_ticks, search_threshold)."""
        self.blocked_count = 0  # consecutive ticks the robot's forward command did not move it (unstick_ticks)
        self.free_count = 0  # consecutive unblocked ticks
        self.unstick_left = 0  # in-place turn ticks left; 0: not freeing itself
        self.unstick_attempt = 0
        self.unstick_dir = 1.0
        self.far_count = 0  # consecutive ticks with no target in view (search_threshold)
        self.search_left = 0  # look-around ticks left; 0: not looking around
        self.search_dir = 1.0
        self.search_wait = 0  # driving ticks before the next look-around may start

    def set_targets(self, targets: NDArray[np.uint8], start_node: int = 0) -> None:
        """Follow a new target sequence (after a re-plan) from ``start_node``.

        The context queue (the robot's own recent frames) and the MPPI warm start stay; the closest node and the
        goal-reached and lost counters start over.

        Raises:
            InputShapeError: targets not (N, H, W, 3) uint8 with N >= 1.
            VnmConfigError: start_node out of range.
        """
        self.targets = self._encode_targets(targets, start_node)
        self.closest = start_node
        self.progress = ProgressFilter(self.num_nodes, self.cfg.filter_cells, start_node)
        self.reach_count = 0
        self.lost_count = 0
        self.relocalize_next = False
        self.travelled = 0.0
        self.stop_floor = -1
        self._reset_recovery()

    def relocalize(self) -> None:
        """Search all targets on the next tick (e.g. after the caller re-planned)."""
        self.relocalize_next = True

    @torch.inference_mode()
    def _distances(self, obs: torch.Tensor, start: int, end: int) -> tuple[torch.Tensor, torch.Tensor]:
        ve = self.model.vision_encoder
        obs_tok = torch.stack(list(self.tokens), dim=1)  # (1, c + 1, D): cached per frame, shared by nodes
        conds, dists = [], []
        for s in range(start, end, self.cfg.batch_nodes):
            e = min(end, s + self.cfg.batch_nodes)
            n = e - s
            goal_tok = ve.encode_goal(obs.expand(n, -1, -1, -1), self.targets[s:e])
            cond = ve.fuse(obs_tok.expand(n, -1, -1), goal_tok, torch.zeros(n, dtype=torch.long))
            conds.append(cond)
            dists.append(self.model.dist_pred_net(cond).squeeze(-1))
        return torch.cat(conds), torch.cat(dists)

    @torch.inference_mode()
    def sample_waypoints(self, cond: torch.Tensor, seed: int) -> NDArray[np.float64]:
        """Diffusion-sample waypoint sets for one context vector.

        Args:
            cond: (D,) observation/goal context.
            seed: sampling seed.

        Returns:
            (num_samples, len_traj_pred, 2) waypoints in metres (robot frame).
        """
        return sample_lanes(self.model, self.scheduler, cond[None], [seed], self.cfg.num_samples,
                            self.cfg.metres_per_unit)[0]

    def _select(self, samples: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.cfg.selection == "consistent" and self.previous is not None and samples.shape[1] > 1:
            prev, v, w = self.previous
            dt = self.cfg.mppi.dt
            th = w * dt  # the executed command's motion, exactly (differential drive, constant v and w)
            dx, dy = ((v / w) * math.sin(th), (v / w) * (1.0 - math.cos(th))) if abs(w) > 1e-9 else (v * dt, 0.0)
            c, s = math.cos(th), math.sin(th)
            carried = (prev - np.array([dx, dy])) @ np.array([[c, -s], [s, c]])  # R(-th) (p - d), row vectors
            cost = np.linalg.norm(samples[:, :-1] - carried[None, 1:], axis=-1).sum(axis=1)
            return samples[int(np.argmin(cost))]
        if self.cfg.selection in ("first", "consistent") or samples.shape[0] == 1:
            return samples[0]
        flat = samples.reshape(samples.shape[0], -1)
        d = np.linalg.norm(flat[:, None] - flat[None], axis=-1).sum(axis=1)
        return samples[int(np.argmin(d))]

    def step(self, obs_rgb: NDArray[np.uint8]) -> NavStep:
        """Run one control tick (:meth:`begin`, the diffusion sampling, :meth:`finish`).

        Args:
            obs_rgb: (H, W, 3) uint8 current camera image.

        Returns:
            The tick's commands and diagnostics.

        Raises:
            InputShapeError: not a uint8 (H, W, 3) image.
        """
        tick = self.begin(obs_rgb)
        return self.finish(tick, self.sample_waypoints(tick.cond, tick.seed))

    def begin(self, obs_rgb: NDArray[np.uint8], closest: int | None = None, moved: float = 0.0) -> PendingTick:
        """First half of a tick: context queue and localisation, up to the subgoal's context vector.

        Several navigators (lanes) can then sample their waypoints in one batch with :func:`sample_lanes`
        and each end its tick with :meth:`finish`.

        Args:
            obs_rgb: (H, W, 3) uint8 current camera image.
            closest: a diagnostic: the closest node given from outside (the truth), instead of the distance
                head's; the subgoal is then the node after it (the goal at the end).
            moved: odometry distance (m) driven since the previous tick (the ``advance_min_m`` gate).

        Returns:
            The tick's state before sampling.

        Raises:
            InputShapeError: not a uint8 (H, W, 3) image.
        """
        o = np.asarray(obs_rgb)
        if o.ndim != 3 or o.shape[-1] != 3 or o.dtype != np.uint8:
            raise InputShapeError(f"obs_rgb: expected uint8 (H, W, 3), got {o.dtype} {o.shape}")
        cfg = self.cfg
        if cfg.unstick_ticks and self.previous is not None and self.unstick_left == 0:
            v_prev = self.previous[1]
            blocked = v_prev >= 0.05 and moved < cfg.unstick_moved_m
            self.blocked_count = self.blocked_count + 1 if blocked else 0
            self.free_count = 0 if blocked else self.free_count + 1
            if self.free_count >= cfg.unstick_reset:
                self.unstick_attempt = 0
        with torch.inference_mode():
            ve = self.model.vision_encoder
            frame = ve.features(preprocess(o, self.mcfg.image_size, cfg.crop_aspect))[0]
            token = ve.encode_frames(frame[None])
        reps = 1 if self.queue else self.mcfg.context_size + 1
        self.queue.extend([frame] * reps)
        self.tokens.extend([token] * reps)
        obs = torch.cat(list(self.queue), dim=0)[None]
        n = self.num_nodes
        if closest is not None:
            if not 0 <= closest < n:
                raise VnmConfigError(f"closest: {closest} outside [0, {n})")
            start, end = closest, min(closest + 2 + cfg.subgoal_offset, n)
            conds, dists_t = self._distances(obs, start, end)
            dists = dists_t.double().numpy()
            self.closest = closest
            return PendingTick(cond=conds[end - start - 1], seed=cfg.seed + self.tick, start=start,
                               sg=end - start - 1, d_min=float(dists[0]), distances=dists, relocalized=False)
        relocalized = self.relocalize_next
        filtered = cfg.localizer == "odometry"
        if filtered:
            if relocalized:
                self.progress.reset(None)
            else:
                self.progress.predict(max(0.0, float(moved)) / cfg.filter_spacing_m, cfg.filter_motion_var)
                self.closest = self.progress.most_likely()  # the window's centre: the moved belief's node
        if relocalized:
            start, end = 0, n
            self.relocalize_next = False
        else:
            back = cfg.radius if cfg.back_radius is None else cfg.back_radius
            ahead = max(cfg.radius, 1 + cfg.subgoal_offset) if cfg.subgoal_offset else cfg.radius  # holds the subgoal
            floor = min(self.stop_floor, self.closest + cfg.radius + 1)  # stop_radius_m: holds the floor node
            ahead = max(ahead, floor - self.closest)
            start, end = max(self.closest - back, 0), min(self.closest + ahead + 1, n)
        conds, dists_t = self._distances(obs, start, end)
        dists = dists_t.double().numpy()
        self.travelled += max(0.0, float(moved))
        allowed = dists
        if filtered:
            self.progress.update(start, distance_weights(dists, cfg.filter_cap, cfg.filter_tau))
            best = int(np.clip(self.progress.most_likely(), start, end - 1))
            allowed = np.where(np.arange(start, end) == best, 0.0, np.inf)
        if not relocalized and end > self.closest + cfg.radius + 1:  # the closest node stays within nav radius
            allowed = np.where(np.arange(start, end) > self.closest + cfg.radius, np.inf, allowed)
        if cfg.advance_min_m > 0 and not relocalized and self.travelled < cfg.advance_min_m:
            allowed = np.where(np.arange(start, end) > self.closest, np.inf, allowed)  # not forward yet
        if not np.isfinite(allowed).any():  # the filter's node lies beyond the radius or the odometry gate
            allowed = np.where(np.arange(start, end) == self.closest, 0.0, np.inf)
        min_idx = int(np.argmin(allowed))
        d_min = float(dists[min_idx])
        if start + min_idx > self.closest:
            self.travelled = 0.0
        self.closest = start + min_idx
        sg = min(min_idx + int(d_min < cfg.close_threshold) + cfg.subgoal_offset, end - start - 1)
        if not relocalized and self.stop_floor >= 0:  # not before the node after a stopped subgoal
            sg = max(sg, min(self.stop_floor, self.closest + cfg.radius + 1, end - 1) - start)
        return PendingTick(cond=conds[sg], seed=cfg.seed + self.tick, start=start, sg=sg, d_min=d_min,
                           distances=dists, relocalized=relocalized)

    def _unstick(self) -> bool:
        """The pinned-robot rule (``unstick_ticks``): True while this tick turns in place to free the robot."""
        cfg = self.cfg
        if not cfg.unstick_ticks:
            return False
        if self.unstick_left == 0 and self.blocked_count >= cfg.unstick_ticks:
            self.unstick_attempt += 1
            k = self.unstick_attempt
            self.unstick_dir = 1.0 if k % 2 else -1.0  # left, right, left, ...
            turn = math.radians(cfg.unstick_turn_deg) * (1 if k == 1 else 2)  # then across to the other side
            self.unstick_left = max(1, math.ceil(turn / (cfg.mppi.w_max * cfg.mppi.dt) - 1e-9))
            self.blocked_count = 0
        if self.unstick_left > 0:
            self.unstick_left -= 1
            return True
        return False

    def _search(self, d_min: float) -> bool:
        """The look-around rule (``search_threshold``): True while this tick turns in place to find a target."""
        cfg = self.cfg
        if cfg.search_threshold <= 0:
            return False
        far = d_min > cfg.search_threshold
        if self.search_left > 0:
            if not far:  # a target is back in view: drive on
                self.search_left, self.far_count = 0, 0
                return False
            self.search_left -= 1
            if self.search_left == 0:  # a whole turn without one: drive a while before looking again
                self.search_wait, self.far_count = cfg.search_cooldown, 0
            return True
        self.search_wait = max(0, self.search_wait - 1)
        self.far_count = self.far_count + 1 if far else 0
        if self.far_count >= cfg.search_patience and self.search_wait == 0:
            last_w = self.previous[2] if self.previous is not None else 0.0
            self.search_dir = -1.0 if last_w < 0 else 1.0
            self.search_left = cfg.search_ticks - 1
            return True
        return False

    def finish(self, tick: PendingTick, samples: NDArray[np.float64]) -> NavStep:
        """Second half of a tick: select a waypoint set, control, goal-reached and lost rules.

        Args:
            tick: from :meth:`begin` of this navigator, this tick.
            samples: (num_samples, len_traj_pred, 2) waypoints (m) sampled for ``tick.cond`` with ``tick.seed``.

        Returns:
            The tick's commands and diagnostics.
        """
        cfg = self.cfg
        n = self.num_nodes
        start, sg, d_min, dists = tick.start, tick.sg, tick.d_min, tick.distances
        wp = self._select(samples)
        stop = cfg.stop_radius_m > 0 and float(waypoint_reach(wp)) < cfg.stop_radius_m
        if stop and start + sg < n - 1:
            self.stop_floor = max(self.stop_floor, start + sg + 1)
        # In-place turns at w_max: free a pinned robot first, else look around for a target in view.
        turn_dir = self.unstick_dir if self._unstick() else self.search_dir if self._search(d_min) else 0.0
        if turn_dir:
            v, w = 0.0, turn_dir * cfg.mppi.w_max
            self.mppi.hold()
        elif stop and cfg.stop_hold:
            v, w = 0.0, 0.0  # the action head says stop: hold, do not let MPPI turn against the origin
            self.mppi.hold()
        elif cfg.controller == "mppi":
            v, w = self.mppi.command(wp, cfg.waypoint_dt)
        else:
            k = min(cfg.pd_waypoint, wp.shape[0] - 1)
            v, w = pd_control(wp[k], (k + 1) * cfg.waypoint_dt, cfg.mppi.v_max, cfg.mppi.w_max)
        self.previous = (wp, v, w)
        at_goal = self.closest == n - 1 and d_min < cfg.reach_threshold
        self.reach_count = self.reach_count + 1 if at_goal else 0
        self.lost_count = self.lost_count + 1 if d_min > cfg.lost_threshold else 0
        lost = self.lost_count >= cfg.lost_patience
        if lost:
            self.relocalize_next = True
            self.lost_count = 0
        self.tick += 1
        return NavStep(
            v=v,
            w=w,
            waypoints=wp,
            samples=samples,
            closest_node=self.closest,
            subgoal_idx=start + sg,
            distances=dists,
            window_start=start,
            reached=self.reach_count >= cfg.reach_patience,
            lost=lost,
            relocalized=tick.relocalized,
        )


@dataclass(frozen=True)
class PendingTick:
    """A tick between :meth:`Navigator.begin` and :meth:`Navigator.finish`.

    Attributes:
        cond: (D,) context vector of the subgoal.
        seed: diffusion sampling seed of this tick.
        start: first target index of the localisation window.
        sg: subgoal index within the window.
        d_min: smallest predicted distance in the window.
        distances: (W,) predicted distances over the window.
        relocalized: this tick searched all targets.
    """

    cond: torch.Tensor
    seed: int
    start: int
    sg: int
    d_min: float
    distances: NDArray[np.float64]
    relocalized: bool


@torch.inference_mode()
def sample_lanes(
    model: NoMaD,
    scheduler: DDPMScheduler,
    conds: torch.Tensor,
    seeds: list[int],
    num_samples: int,
    metres_per_unit: float,
) -> NDArray[np.float64]:
    """Diffusion-sample waypoint sets for several context vectors (lanes) in one batch.

    Lane ``l``'s noise comes from its own generator seeded ``seeds[l]`` in the order a single lane draws it,
    and every row of the network's batch depends only on its own inputs and the batch shape: a lane's samples
    do not depend on what the other lanes hold (so pad to a fixed lane count to make them independent of how
    many lanes are live). One lane is :meth:`Navigator.sample_waypoints`.

    Args:
        model: NoMaD (eval mode).
        scheduler: its DDPM scheduler.
        conds: (L, D) context vectors.
        seeds: L sampling seeds.
        num_samples: K waypoint sets per lane.
        metres_per_unit: waypoint scale.

    Returns:
        (L, K, len_traj_pred, 2) waypoints in metres (robot frame).

    Raises:
        VnmConfigError: ``seeds`` does not have one entry per lane.
    """
    lanes = int(conds.shape[0])
    if len(seeds) != lanes or lanes < 1:
        raise VnmConfigError(f"sample_lanes: {len(seeds)} seeds for {lanes} context vectors")
    k, t_len = num_samples, model.config.len_traj_pred
    gens = [torch.Generator().manual_seed(int(s)) for s in seeds]
    net = model.noise_pred_net
    steps = scheduler.timesteps
    # A lane's condition is shared by its K samples: FiLM biases once per step and lane, repeated over samples.
    films = [net.precompute_film(steps, conds[i]) for i in range(lanes)]
    row = {int(t): i for i, t in enumerate(steps.tolist())}

    def eps_fn(x: torch.Tensor, t: int) -> torch.Tensor:
        i = row[t]
        return net.forward_film(
            x, [torch.cat([fl[j][i : i + 1].expand(k, -1) for fl in films]) for j in range(len(films[0]))]
        )

    nact = scheduler.sample_lanes(eps_fn, (k, t_len, 2), gens)
    wp = naction_to_waypoints(nact, model.config.action_min, model.config.action_max) * metres_per_unit
    return wp.double().numpy().reshape(lanes, k, t_len, 2)


@torch.inference_mode()
def sample_batch(model: NoMaD, conds: torch.Tensor, num_samples: int, seed: int) -> torch.Tensor:
    """Diffusion-sample waypoint sets for a batch of context vectors, all of its noise from one generator.

    The rows (``num_samples`` per context, context-major) draw their noise from one generator seeded ``seed`` and
    go through the full noise-prediction network, as a batch of offline examples is scored (the checkpoint
    probes in ``tools/``). A context's samples therefore depend on the rest of the batch; for samples that do
    not, use :func:`sample_lanes`.

    Args:
        model: NoMaD (eval mode).
        conds: (B, D) context vectors.
        num_samples: K waypoint sets per context.
        seed: seed of the generator.

    Returns:
        (B, K, len_traj_pred, 2) waypoints in label units (robot frame; times ``metres_per_unit`` for metres).
    """
    mc = model.config
    scheduler = DDPMScheduler(mc.num_diffusion_iters)
    gen = torch.Generator().manual_seed(seed)
    x = conds.repeat_interleave(num_samples, 0)

    def eps(s: torch.Tensor, t: int) -> torch.Tensor:
        out: torch.Tensor = model.noise_pred_net(sample=s, timestep=torch.full((s.shape[0],), t), global_cond=x)
        return out

    nact = scheduler.sample(eps, (x.shape[0], mc.len_traj_pred, 2), gen)
    wp = naction_to_waypoints(nact, mc.action_min, mc.action_max)
    return wp.reshape(conds.shape[0], num_samples, mc.len_traj_pred, 2)
