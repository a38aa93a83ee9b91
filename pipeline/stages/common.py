"""Config pieces shared by several stages (not a stage): the camera fields, env names, a user mesh's digest for
the key, and the traversability grid of a scene."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.core.hashing import sha256_file
from pipeline.errors import ConfigError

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


def scene_grid(scene: Scene, robot_radius: float, resolution: float) -> OccupancyGrid:
    from pipeline.sim.occupancy import OccupancyGrid

    return OccupancyGrid.from_scene(scene, robot_radius=robot_radius, resolution=resolution)
