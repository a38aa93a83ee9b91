"""``gsplatvnm`` (and ``gsplatvnm-replan``) targets: splat renders along the ``plan`` stage's A* path between the
localised start and goal (GSplatVNM sec. III)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from pipeline.artefacts import targets as out
from pipeline.core.stage import Dep, StageContext
from pipeline.io.mcap_io import McapWriter


def deps(cfg: Any) -> dict[str, Dep]:
    """The plan, splat, episodes and localize artefacts; sfm for the world-frame target poses (evaluation only)."""
    return {"plan": Dep("plan"), "splat": Dep("splat"), "episodes": Dep("episodes"), "localize": Dep("localize"),
            "sfm": Dep("sfm")}


def build(ctx: StageContext, cfg: Any, w: McapWriter, episodes: list[Any], goal_images: dict[int, Any],
          advance: Callable[[], None]) -> int:
    """Write every episode's targets; returns the splat's PLY bytes (the run-time map)."""
    from pipeline.artefacts.plan import read_plans
    from pipeline.artefacts.sfm import world_from_splat
    from pipeline.artefacts.splat import load_splat, read_info, splat_camera
    from pipeline.geometry import matrix_to_pose2d, to_metric
    from pipeline.nav.astar import corner_poses, turn_poses

    with ctx.open_input("plan") as r:
        plans = read_plans(r)
    est = {}
    with ctx.open_input("localize") as r:
        for t, m in r.messages("/localize/estimates"):
            w.write("/targets/localization", m, t)
            est[(m.episode, m.role)] = m
    with ctx.open_input("splat") as r:
        model = load_splat(r)
        cam = splat_camera(r, width=cfg.width)  # the robot camera's resolution
        storage = int(read_info(r).ply_bytes)
    with ctx.open_input("sfm") as r:
        world_from_s = world_from_splat(r)
    for ep in episodes:
        plan = plans.get(ep.index)
        if plan is None or not plan.ok:
            out.write_plan(w, ep.index, np.zeros((0, 3)), False, plan.reason if plan else "no plan", cfg.method)
            advance()
            continue
        poses = corner_poses(plan.poses[1:], cfg.corner_step_deg)
        s = est[(ep.index, "start")].estimate if (ep.index, "start") in est else None
        if s is not None and len(poses):  # turn from the estimated start heading towards the path first
            turn = turn_poses((plan.poses[0, 0], plan.poses[0, 1], s.yaw), (poses[0, 0], poses[0, 1]),
                              cfg.turn_step_deg)
            poses = np.concatenate([turn, poses])
        world = np.array([matrix_to_pose2d(to_metric(world_from_s, cam.rig.T_world_cam(p[None])[0]))
                          for p in poses]).reshape(-1, 3)
        out.write_plan(w, ep.index, poses, True, "", cfg.method, world=world)
        out.write_rendered(w, ep.index, cam.render(model, poses))
        out.write_goal(w, ep.index, len(poses), goal_images[ep.index])
        advance()
    return storage
