"""``tracking``: the tracking benchmark: how well NoMaD follows a target sequence, on validation scenes.

One ``rollout`` per scene (``val-<first> .. val-<first + scenes - 1>`` by default, or the envs named in
``envs``) with ``trials`` episodes each, at the paper's protocol (500 steps, 0.5 m radius; 1.0 m on ``large``)
and the targets of ``method`` (``oracle``: simulator renders along the true shortest path, so that only the
navigation model is measured). The report gives SR with its Wilson interval, SPL, how episodes ended (reached /
stopped early = a false arrival / max_steps) and two diagnostics of the navigator's localisation along the
sequence: the share of steps whose closest node is within one node of the true nearest target, and the
median distance of the robot to the target path (the polyline start -> targets -> goal). Two more say why an
episode failed: the share of steps the robot was pressed against an obstacle (a forward command that barely
moved it), and the SR of the episodes that start facing away from the path (more than 90 degrees to turn).

Every default of the navigation model and loop is chosen with this benchmark on ``val-<k>`` scenes; the test
envs (small, medium, large) are only run to report (``envs=small,medium,large``).

Output ``tracking.mcap``: ``/tracking/summary`` (Scalars), ``/tracking/episodes`` (one Scalars per episode,
in env order; the env of each is in the ``gsplatvnm.tracking`` metadata record), sidecars ``report.md`` and
``episodes.csv``.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.artefacts.tracking import EPISODES_CSV, REPORT, TOPICS, write_tracking
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import ConfigError
from pipeline.geometry import waypoint_reach
from pipeline.io.schemas import pb
from pipeline.nav.astar import aim_point, facing_turn

END_CLASSES = ("reached", "stopped early", "max_steps", "no targets")


@dataclass(frozen=True)
class TrackingConfig:
    """Args:
    scenes: validation scenes <family>-<first_scene> .. <family>-<first_scene + scenes - 1> (ignored when envs is
        set).
    first_scene: first validation scene index.
    family: the validation family: ``val`` (the training generator's scale) or ``val-<variant>`` (a variant of
        ``datasets/scenes/train.toml``, e.g. ``val-wide``: floors at the evaluation envs' scale).
    envs: explicit envs instead of the val scenes (e.g. small,medium,large to report on the test envs).
    trials: episodes per scene.
    max_steps: control steps per episode (paper: 500).
    method: the targets followed (oracle: ground-truth renders; any targets method works).
    """

    scenes: int = 8
    first_scene: int = 0
    family: str = "val"
    envs: tuple[str, ...] = ()
    trials: int = 5
    max_steps: int = 500
    method: str = "oracle"

    def __post_init__(self) -> None:
        if not self.envs and not 1 <= self.scenes <= 1000:
            raise ConfigError(f"tracking.scenes: {self.scenes} must be in [1, 1000]")
        if self.first_scene < 0:
            raise ConfigError(f"tracking.first_scene: {self.first_scene} must be >= 0")
        if not (self.family == "val" or self.family.startswith("val-") and self.family[4:].isidentifier()):
            raise ConfigError(f"tracking.family: {self.family!r} is not a validation family (val or val-<variant>)")

    def env_names(self) -> list[str]:
        """The envs of the benchmark, in report order."""
        if self.envs:
            return list(self.envs)
        return [f"{self.family}-{k}" for k in range(self.first_scene, self.first_scene + self.scenes)]


def _deps(cfg: TrackingConfig) -> dict[str, Dep]:
    deps = {}
    for env in cfg.env_names():
        p = {"env": env, "method": cfg.method, "trials": str(cfg.trials), "rollout.max_steps": str(cfg.max_steps)}
        deps[f"rollout:{env}"] = Dep("rollout", p)
        deps[f"targets:{env}"] = Dep("targets", p)
        deps[f"episodes:{env}"] = Dep("episodes", p)
    return deps


def end_class(success: bool, reason: str) -> str:
    """How an episode ended: one of :data:`END_CLASSES` (success first: the robot entered the radius)."""
    from pipeline.report import outcome_class

    c = outcome_class(success, reason)
    if success:
        return "reached"
    return c if c in END_CLASSES else "max_steps"


def distance_to_polyline(points: NDArray[np.float64], poly: NDArray[np.float64]) -> NDArray[np.float64]:
    """Euclidean distance of each point to a polyline.

    Args:
        points: (N, 2).
        poly: (K, 2), K >= 1.

    Returns:
        (N,) distances.
    """
    if len(poly) == 1:
        return np.asarray(np.hypot(*(points - poly[0]).T))
    a, b = poly[:-1], poly[1:]  # (S, 2)
    ab = b - a
    L2 = np.maximum((ab**2).sum(axis=1), 1e-12)
    t = np.clip(((points[:, None, :] - a[None]) * ab[None]).sum(axis=2) / L2[None], 0.0, 1.0)  # (N, S)
    proj = a[None] + t[..., None] * ab[None]
    return np.asarray(np.linalg.norm(points[:, None, :] - proj, axis=2).min(axis=1))


def blocked_steps(pos: NDArray[np.float64], v: NDArray[np.float64], dt: float, frac: float = 0.25,
                  v_min: float = 0.05) -> int:
    """Steps on which the robot was pressed against an obstacle: a forward command of at least ``v_min`` (m/s)
    moved it less than ``frac`` of ``v dt`` (the simulator blocks or deflects a step into an occupied cell).

    Args:
        pos: (N, 2) true positions at the steps.
        v: (N,) forward commands issued at them (step i moves pos[i] to pos[i + 1]).
        dt: control period (s).
    """
    if len(pos) < 2:
        return 0
    moved = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    cmd = v[:-1]
    return int(np.sum((cmd >= v_min) & (moved < frac * cmd * dt)))


STOP_RADIUS_M = 0.05
"""A selected waypoint set that stays within this distance of the robot (m) is a stop output."""


def stop_steps(steps: list[pb.RolloutStep], last_node: int, radius: float = STOP_RADIUS_M) -> int:
    """Navigator steps on which the action head said stop short of the goal: every selected waypoint within
    ``radius`` of the robot while the subgoal is not the last node (a "mid-path stop": the head takes an
    intermediate view for the goal; MPPI then turns the robot on the spot, datasets/results/navloop-stops-2026-12-18).

    Args:
        steps: the episode's steps (turn-in-place steps, without waypoints, do not count).
        last_node: index of the goal in the target sequence.
    """
    n = 0
    for s in steps:
        if len(s.waypoints) and s.subgoal < last_node:
            n += int(float(waypoint_reach(np.asarray(s.waypoints, dtype=np.float64).reshape(-1, 2))) < radius)
    return n


def start_turn_deg(start: tuple[float, float, float], poly: NDArray[np.float64], ahead_m: float = 1.0) -> float:
    """How far the robot must turn at the start to face the target path: the absolute angle (degrees) between
    its heading and the bearing of the first path point at least ``ahead_m`` away (else the last point).

    Args:
        start: (x, y, yaw) start pose.
        poly: (K, 2) the target path (nodes, then the goal).
    """
    if not len(poly):
        return float("nan")
    return abs(math.degrees(facing_turn(start, aim_point(start, poly, ahead_m))))


@dataclass(frozen=True)
class EpisodeTracking:
    """Tracking diagnostics of one episode."""

    env: str
    episode: int
    success: bool
    spl: float
    end: str
    steps: int
    geodesic_m: float
    final_distance_m: float
    node_within_one: float  # share of steps whose closest node is within one node of the true nearest
    median_path_distance_m: float
    node_hits: int
    node_steps: int
    path_distances: NDArray[np.float64]
    blocked_steps: int = 0  # steps pressed against an obstacle (see blocked_steps)
    stop_steps: int = 0  # mid-path stop outputs of the action head (see stop_steps)
    start_turn_deg: float = float("nan")  # turn needed at the start to face the target path


def episode_tracking(env: str, outcome: pb.RolloutOutcome, steps: list[pb.RolloutStep], plan: pb.Plan | None,
                     episode: pb.Episode) -> EpisodeTracking:
    """Diagnostics of one rollout episode against its target sequence (plan poses, then the goal).

    The target nodes are the plan's poses followed by the goal image's pose (the goal), as the navigator
    sees them; the true nearest node of a step is the one whose position is nearest to the robot's. The node
    and path diagnostics count the navigator's steps (an in-place turn before the loop has no distances).
    """
    nodes = np.array([[q.x, q.y] for q in plan.poses] if plan is not None else [], dtype=np.float64).reshape(-1, 2)
    goal = np.array([[episode.goal.x, episode.goal.y]])
    nodes = np.concatenate([nodes, goal])
    poly = np.concatenate([np.array([[episode.start.x, episode.start.y]]), nodes])
    pos = np.array([[s.pose_gt.x, s.pose_gt.y] for s in steps], dtype=np.float64).reshape(-1, 2)
    # The navigator's steps: an in-place turn before the loop (rollout.align_start_deg) localises nothing.
    nav = np.array([len(s.distances) > 0 for s in steps], dtype=bool)
    hits = 0
    path_d = np.zeros(0)
    if nav.any():
        true_near = np.argmin(np.linalg.norm(pos[nav, None, :] - nodes[None], axis=2), axis=1)
        est = np.array([s.closest_node for s in steps])[nav]
        hits = int(np.sum(np.abs(est - true_near) <= 1))
        path_d = distance_to_polyline(pos[nav], poly)
    stamps = np.array([s.timestamp.seconds + 1e-9 * s.timestamp.nanos for s in steps])
    dt = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 0.0
    dt = dt if dt > 0 else 0.5  # the control period, from the step stamps
    blocked = blocked_steps(pos, np.array([s.v for s in steps], dtype=np.float64), dt)
    return EpisodeTracking(
        env=env, episode=int(outcome.episode), success=bool(outcome.success), spl=float(outcome.spl),
        end=end_class(outcome.success, outcome.reason), steps=int(outcome.steps),
        geodesic_m=float(outcome.geodesic_m), final_distance_m=float(outcome.final_distance_m),
        node_within_one=hits / int(nav.sum()) if nav.any() else float("nan"),
        median_path_distance_m=float(np.median(path_d)) if len(path_d) else float("nan"),
        node_hits=hits, node_steps=int(nav.sum()), path_distances=path_d, blocked_steps=blocked,
        stop_steps=stop_steps(steps, len(nodes) - 1),
        start_turn_deg=start_turn_deg((episode.start.x, episode.start.y, episode.start.yaw), nodes))


def summarize(rows: list[EpisodeTracking]) -> dict[str, float]:
    """SR with its Wilson interval, SPL, end classes, false-arrival rate and the pooled diagnostics."""
    from pipeline.report import wilson_interval

    n = len(rows)
    k = sum(r.success for r in rows)
    lo, hi = wilson_interval(k, n)
    steps = sum(r.node_steps for r in rows)
    dists = np.concatenate([r.path_distances for r in rows]) if rows else np.zeros(0)
    out = {"episodes": float(n), "sr": k / max(n, 1), "sr_low": lo, "sr_high": hi,
           "spl": float(np.mean([r.spl for r in rows])) if rows else 0.0,
           "node_within_one": sum(r.node_hits for r in rows) / steps if steps else float("nan"),
           "median_path_distance_m": float(np.median(dists)) if len(dists) else float("nan"),
           "p90_path_distance_m": float(np.quantile(dists, 0.9)) if len(dists) else float("nan")}
    for c in END_CLASSES:
        out[c.replace(" ", "_")] = float(sum(r.end == c for r in rows))
    out["false_arrival_rate"] = out["stopped_early"] / max(n, 1)
    out["blocked_share"] = sum(r.blocked_steps for r in rows) / steps if steps else float("nan")
    out["stop_share"] = sum(r.stop_steps for r in rows) / steps if steps else float("nan")
    away = [r for r in rows if r.start_turn_deg > 90.0]
    out["facing_away"] = float(len(away))
    out["sr_facing_away"] = sum(r.success for r in away) / len(away) if away else float("nan")
    return out


def report_markdown(rows: list[EpisodeTracking], title: str) -> str:
    """The benchmark's tables: one line per env and the total."""
    lines = [f"# {title}", "",
             "| env | n | SR | 95 % CI | SPL | reached | stopped early | max_steps | node +-1 | median path m "
             "| blocked steps | mid-path stops | SR facing away (n) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    groups: dict[str, list[EpisodeTracking]] = {}
    for r in rows:
        groups.setdefault(r.env, []).append(r)
    for env, rs in [*groups.items(), ("all", rows)]:
        s = summarize(rs)
        lines.append(f"| {env} | {int(s['episodes'])} | {s['sr']:.2f} | {s['sr_low']:.2f}-{s['sr_high']:.2f} | "
                     f"{s['spl']:.2f} | {int(s['reached'])} | {int(s['stopped_early'])} | {int(s['max_steps'])} | "
                     f"{s['node_within_one']:.2f} | {s['median_path_distance_m']:.2f} | "
                     f"{100 * s['blocked_share']:.1f} % | {100 * s['stop_share']:.1f} % | "
                     f"{s['sr_facing_away']:.2f} ({int(s['facing_away'])}) |")
    lines += ["", "node +-1: share of steps whose closest node is within one node of the true nearest target; "
              "median path m: median distance of the robot to the target path; blocked steps: share of steps "
              "a forward command was blocked by an obstacle; mid-path stops: share of steps the action head output "
              f"a stop (every waypoint within {100 * STOP_RADIUS_M:.0f} cm) for a subgoal short of the goal; facing "
              "away: episodes that start more than 90 deg from the bearing of the target path."]
    return "\n".join(lines) + "\n"


@stage("tracking", config=TrackingConfig, deps=_deps, topics=TOPICS,
       description="tracking benchmark: rollouts on val scenes, SR (Wilson), end classes, node accuracy")
def tracking_stage(ctx: StageContext, cfg: TrackingConfig) -> None:
    rows: list[EpisodeTracking] = []
    for env in cfg.env_names():
        with ctx.open_input(f"episodes:{env}") as r:
            episodes = {m.index: m for m in r.read_all("/episodes", pb.Episode)}
        with ctx.open_input(f"targets:{env}") as r:
            plans = {p.episode: p for p in r.read_all("/targets/plan", pb.Plan)}
        with ctx.open_input(f"rollout:{env}") as r:
            outcomes = sorted(r.read_all("/rollout/outcome", pb.RolloutOutcome), key=lambda o: o.episode)
            by_ep: dict[int, list[pb.RolloutStep]] = {}
            if "/rollout/steps" in r.topics:
                for m in r.read_all("/rollout/steps", pb.RolloutStep):
                    by_ep.setdefault(m.episode, []).append(m)
        for o in outcomes:
            rows.append(episode_tracking(env, o, sorted(by_ep.get(o.episode, []), key=lambda s: s.step),
                                         plans.get(o.episode), episodes[o.episode]))
    summary = summarize(rows)
    md = report_markdown(rows, f"Tracking benchmark ({cfg.method} targets, {cfg.trials} episodes per env, "
                               f"max {cfg.max_steps} steps)")
    md_path, csv_path = ctx.path(REPORT), ctx.path(EPISODES_CSV)
    md_path.write_text(md, encoding="utf-8")
    fields = ("env", "episode", "success", "spl", "end", "steps", "geodesic_m", "final_distance_m",
              "node_within_one", "median_path_distance_m", "blocked_steps", "start_turn_deg", "stop_steps")
    with csv_path.open("w", newline="", encoding="utf-8") as f:
        wr = csv.writer(f)
        wr.writerow(fields)
        for row in rows:
            wr.writerow([getattr(row, k) if not isinstance(getattr(row, k), float) else f"{getattr(row, k):.4f}"
                         for k in fields])
    per_episode = [{"episode": float(row.episode), "success": float(row.success), "spl": row.spl,
                    "end": float(END_CLASSES.index(row.end)), "steps": float(row.steps),
                    "node_within_one": row.node_within_one, "median_path_distance_m": row.median_path_distance_m,
                    "blocked_steps": float(row.blocked_steps), "start_turn_deg": row.start_turn_deg,
                    "stop_steps": float(row.stop_steps)}
                   for row in rows]
    with ctx.writer() as w:
        write_tracking(w, summary, per_episode, md_path, csv_path,
                       {"envs": [row.env for row in rows], "method": cfg.method, "end_classes": list(END_CLASSES)})
    ctx.log("\n" + md)
