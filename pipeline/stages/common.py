"""Pieces shared by several stages: camera settings, loading a scene artefact, file digests for the key."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from pipeline.core.hashing import sha256_file
from pipeline.core.stage import Artefact
from pipeline.errors import ConfigError, InputError

if TYPE_CHECKING:
    from pipeline.sim.occupancy import OccupancyGrid
    from pipeline.sim.render import CameraConfig
    from pipeline.sim.scenes import Scene

EVAL_ENVS = ("tiny", "small", "medium", "large")
ROBOT_RADIUS = 0.18
"""The robot's body radius (m): the default of every stage's traversability grid, collision test and clearance
map (:class:`pipeline.sim.robot.RobotConfig`'s default too, which the stages that hold one use)."""
GRID_RESOLUTION = 0.05
"""Cell size (m) of the stages' traversability grids."""
ENV_HELP = "tiny|small|medium|large|train-<k>|val-<k>|<path to a .glb/.gltf/.obj/.ply mesh>"


@dataclass(frozen=True)
class CameraFields:
    """The robot's forward camera (paper: 1280x720, 120 deg, 0.4 m; default 320x180, same FOV).

    Attributes:
        width, height: image size (px).
        hfov_deg: horizontal field of view (deg).
        cam_height: camera height above the floor (m).
        antialias: supersampling factor of the simulator's renders (1: none).
    """

    width: int = 320
    height: int = 180
    hfov_deg: float = 120.0
    cam_height: float = 0.4
    antialias: int = 1

    def camera(self) -> CameraConfig:
        from pipeline.sim.render import CameraConfig

        try:
            return CameraConfig(width=self.width, height=self.height, hfov_deg=self.hfov_deg,
                                height_m=self.cam_height, antialias=self.antialias)
        except ValueError as e:
            raise ConfigError(str(e)) from None


def same_aspect(w: int, h: int, width: int, height: int, tol: float = 0.01) -> bool:
    """True when a ``w`` x ``h`` image has the aspect of ``width`` x ``height`` (within ``tol``, relative), so
    that :func:`resize_rgb` does not distort it."""
    return abs(w / h - width / height) <= tol * width / height


def resize_rgb(rgb: NDArray[np.uint8], width: int, height: int) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 image resized to (height, width, 3) by box filtering (returned as is if already that size)."""
    from PIL import Image

    if rgb.shape[1] == width and rgb.shape[0] == height:
        return rgb
    return np.array(Image.fromarray(rgb).resize((width, height), Image.Resampling.BOX))


def is_mesh_path(env: str) -> bool:
    return env.lower().endswith((".glb", ".gltf", ".obj", ".ply"))


def env_file_digest(env: str) -> dict[str, str]:
    """``{"env_file": sha256}`` when ``env`` is a user mesh path (so editing the file reruns the scene)."""
    if not is_mesh_path(env):
        return {}
    p = Path(env)
    if not p.is_file():
        raise ConfigError(f"env: mesh file {p} not found")
    return {"env_file": sha256_file(p)}


SCENE_TOPICS = {"/scene/info": "gsplatvnm.SceneInfo", "/scene/occupancy": "foxglove.Grid"}
SCENE_FILES = ("scene.json", "mesh.ply", "texture.png")


def load_scene(art: Artefact) -> Scene:
    """The :class:`~pipeline.sim.scenes.Scene` stored in a ``scene`` artefact (sidecars verified)."""
    from pipeline.sim.scenes import Scene

    with art.open() as r:
        for name in SCENE_FILES:
            r.sidecar(name)
    try:
        return Scene.load(art.dir / "scene")
    except ValueError as e:
        raise InputError(f"{art.mcap}: scene sidecars unusable: {e}") from None


def scene_grid(scene: Scene, robot_radius: float, resolution: float) -> OccupancyGrid:
    from pipeline.sim.occupancy import OccupancyGrid

    return OccupancyGrid.from_scene(scene, robot_radius=robot_radius, resolution=resolution)
