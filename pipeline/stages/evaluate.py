"""``evaluate``: SR, SPL, PE-SR, VF-SR, path length, steps and storage of one (env, DB size, method) cell.

VF-SR is the paper's target-following success ("whether NoMaD successfully reaches the final node in the sequence
of target point-of-view images"): the robot came within the success radius of the **pose of the last target view**
(``/targets/plan_world``: where the method's rendered or DB views end, which is not the goal when localisation
was wrong), by its true trajectory: every tick's pose and the pose the episode ended at (the move into the success
radius is the last one). The navigator's own "arrived" claim does not count. The goal image that
follows the target views is not a node with a pose of the method's: reaching the goal is SR.

The artefact is the whole cell as a report needs it: the rows, and per episode its start and goal
(``/evaluate/episodes``) and the robot's true driven path (``/evaluate/trajectory``, ``ok`` = reached), so a
sweep's figures and recording come from its cells alone (and a cell pulled from a results folder stands in for
its whole upstream chain).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.artefacts.evaluate import TOPICS, write_cell
from pipeline.artefacts.rollout import read_outcomes, success_radius_of
from pipeline.artefacts.scene import scene_name
from pipeline.artefacts.targets import final_nodes, read_info
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.io.mcap_io import timestamp
from pipeline.io.schemas import pb
from pipeline.methods import get_method


@dataclass(frozen=True)
class EvaluateConfig:
    """Args: none: the method and its map's bytes come from the targets artefact (``gsplatvnm.targets``)."""


def _deps(cfg: EvaluateConfig) -> dict[str, Dep]:
    del cfg
    return {"rollout": Dep("rollout"), "targets": Dep("targets"), "scene": Dep("scene"), "explore": Dep("explore"),
            "episodes": Dep("episodes")}


@stage("evaluate", config=EvaluateConfig, deps=_deps, topics=TOPICS,
       description="SR, SPL, PE-SR, VF-SR, path length, steps and storage for one env x DB size x method")
def evaluate_stage(ctx: StageContext, cfg: EvaluateConfig) -> None:
    with ctx.open_input("scene") as r:
        env = scene_name(r)
    db_size = int(ctx.input("explore").manifest["components"]["config"]["db_size"])
    pe: dict[int, bool] = {}
    with ctx.open_input("targets") as r:
        info = read_info(r)  # the method, and the bytes of the map it needs at run time (the paper's Table II)
        final = final_nodes(r)  # the final target node's world pose, per episode with targets
        for m in r.read_all("/targets/localization", pb.PoseEstimate):  # where it believed start and goal were
            pe[m.episode] = pe.get(m.episode, True) and m.pe_success
    method = info.method
    with ctx.open_input("rollout") as r:
        outcomes = read_outcomes(r)
        radius = success_radius_of(r)
        driven: dict[int, list[pb.Pose2D]] = {}
        steps = r.read_all("/rollout/steps", pb.RolloutStep) if "/rollout/steps" in r.topics else []
        for m in steps:  # absent when no episode had targets to follow
            driven.setdefault(m.episode, []).append(pb.Pose2D(x=m.pose_gt.x, y=m.pose_gt.y, yaw=m.pose_gt.yaw))
        for o in outcomes:  # where it ended: the steps log each tick's pose before its command, not the last move
            if o.HasField("final_pose") and o.episode in driven:
                driven[o.episode].append(pb.Pose2D(x=o.final_pose.x, y=o.final_pose.y, yaw=o.final_pose.yaw))
    followed = {e: any(math.hypot(p.x - final[e][0], p.y - final[e][1]) <= radius for p in poses)
                for e, poses in driven.items() if e in final}
    with ctx.open_input("episodes") as r:
        episodes = {int(e.index): e for e in r.read_all("/episodes", pb.Episode)}
    storage = info.storage_bytes
    rows = [pb.EvaluationRow(
        timestamp=timestamp(o.episode * 1_000_000_000), env=env, db_size=db_size, method=method,
        episode=o.episode, success=o.success, spl=o.spl,
        pe_success=pe.get(o.episode, get_method(method).world_targets),
        vf_success=followed.get(o.episode, False),
        path_length_m=o.path_length_m, steps=o.steps, sim_time_s=0.5 * o.steps, storage_bytes=storage,
        final_distance_m=o.final_distance_m, reason=o.reason, min_distance_m=o.min_distance_m) for o in outcomes]
    with ctx.writer() as w:
        write_cell(w, rows, episodes, driven, {**summarize(rows), "success_radius_m": radius})
    s = summarize(rows)
    ctx.log(f"{env} DB {db_size} {method}: SR {s['sr']:.2f} SPL {s['spl']:.2f} PE-SR {s['pe_sr']:.2f} "
            f"VF-SR {s['vf_sr']:.2f} storage {storage / 1e6:.1f} MB")


def summarize(rows: list[pb.EvaluationRow]) -> dict[str, float]:
    """Means over episodes (SR, SPL, PE-SR, VF-SR, path length, steps) and the storage."""
    n = len(rows)
    if n == 0:
        return {"episodes": 0.0}
    mean = lambda xs: float(np.mean(xs))  # noqa: E731
    return {
        "episodes": float(n),
        "sr": mean([r.success for r in rows]),
        "spl": mean([r.spl for r in rows]),
        "pe_sr": mean([r.pe_success for r in rows]),
        "vf_sr": mean([r.vf_success for r in rows]),
        "path_length_m": mean([r.path_length_m for r in rows]),
        "steps": mean([r.steps for r in rows]),
        "storage_bytes": float(rows[0].storage_bytes),
    }

