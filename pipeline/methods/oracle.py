"""``oracle`` targets: simulator renders at the poses of the ground-truth shortest path (0.5 m apart), an upper
bound that separates VNM tracking from localisation and planning."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.artefacts import targets as out
from pipeline.artefacts.scene import load_scene
from pipeline.core.stage import Dep, StageContext
from pipeline.io.mcap_io import McapWriter
from pipeline.stages.common import scene_grid

RenderFn = Callable[[NDArray[np.float64]], Any]  # world poses (M, 3) -> (M, H, W, 3) uint8 renders


def deps(cfg: Any) -> dict[str, Dep]:
    """The scene (for its shortest paths and renders) and the episodes."""
    return {"scene": Dep("scene"), "episodes": Dep("episodes")}


def build(ctx: StageContext, cfg: Any, w: McapWriter, episodes: list[Any], goal_images: dict[int, Any],
          advance: Callable[[], None]) -> int:
    """Write every episode's targets, rendered by the simulator; returns 0 (no map is stored)."""
    from pipeline.sim.render import Renderer

    scene = load_scene(ctx.input("scene"))
    renderer = Renderer(scene, cfg.camera())
    shortest_path_targets(cfg, w, episodes, goal_images, advance, scene,
                          lambda poses: [renderer.render_pose(float(x), float(y), float(a)).rgb for x, y, a in poses])
    return 0


def shortest_path_targets(cfg: Any, w: McapWriter, episodes: list[Any], goal_images: dict[int, Any],
                          advance: Callable[[], None], scene: Any, render_poses: RenderFn) -> None:
    """Targets ``cfg.spacing`` apart along each episode's smooth ground-truth shortest path (world frame; with
    ``cfg.path_margin``, one that keeps that clearance from the inflated obstacles where there is room), rendered
    by ``render_poses``, then the goal image; with ``cfg.turn_step_deg``, views that turn the robot at the start
    towards the first of them come first."""
    from pipeline.nav.astar import corner_poses, resample_path, turn_poses

    grid = scene_grid(scene, cfg.robot_radius, cfg.grid_resolution)
    for ep in episodes:
        path = grid.shortest_path((ep.start.x, ep.start.y), (ep.goal.x, ep.goal.y), smooth=True,
                                  margin=cfg.path_margin)
        if len(path) == 0:
            out.write_plan(w, ep.index, np.zeros((0, 3)), False, "goal unreachable", cfg.method)
            advance()
            continue
        poses = resample_path(path, cfg.spacing)[1:]  # the start view is the robot's own observation
        poses = corner_poses(poses, cfg.corner_step_deg)
        if len(poses):
            turn = turn_poses((ep.start.x, ep.start.y, ep.start.yaw), (poses[0, 0], poses[0, 1]),
                              cfg.turn_step_deg)
            poses = np.concatenate([turn, poses])
        out.write_plan(w, ep.index, poses, True, "", cfg.method)
        out.write_rendered(w, ep.index, render_poses(poses))
        out.write_goal(w, ep.index, len(poses), goal_images[ep.index])
        advance()
