"""``splat-oracle`` targets: the splat's renders at the oracle's poses (the ground-truth shortest path, mapped into
the splat's frame by the SfM alignment to the truth): rendering is measured apart from localisation and
planning."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.artefacts.scene import load_scene
from pipeline.core.stage import Dep, StageContext
from pipeline.io.mcap_io import McapWriter
from pipeline.methods.oracle import shortest_path_targets


def deps(cfg: Any) -> dict[str, Dep]:
    """The oracle's inputs plus the splat and the SfM alignment to the truth."""
    return {"scene": Dep("scene"), "episodes": Dep("episodes"), "splat": Dep("splat"), "sfm": Dep("sfm")}


def build(ctx: StageContext, cfg: Any, w: McapWriter, episodes: list[Any], goal_images: dict[int, Any],
          advance: Callable[[], None]) -> int:
    """Write every episode's targets, rendered by the splat; returns the splat's PLY bytes (the run-time map)."""
    from pipeline.artefacts.sfm import world_from_splat
    from pipeline.artefacts.splat import load_splat, read_info, splat_camera
    from pipeline.geometry import camera_pose, matrix_to_pose2d, to_metric

    with ctx.open_input("splat") as r:
        model = load_splat(r)
        cam = splat_camera(r, width=cfg.width)  # the robot camera's resolution
        storage = int(read_info(r).ply_bytes)
    with ctx.open_input("sfm") as r:  # the SfM alignment to the truth (evaluation only)
        splat_from_world = np.asarray(np.linalg.inv(world_from_splat(r)), dtype=np.float64)

    def render(poses: NDArray[np.float64]) -> Any:
        q = np.array([matrix_to_pose2d(to_metric(splat_from_world, camera_pose(x, y, a, cfg.cam_height)))
                      for x, y, a in poses]).reshape(-1, 3)
        return cam.render(model, q)

    shortest_path_targets(cfg, w, episodes, goal_images, advance, load_scene(ctx.input("scene")), render)
    return storage
