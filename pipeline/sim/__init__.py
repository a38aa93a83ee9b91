"""Simulator library: procedural scenes, ray-cast renderer, robot, occupancy grid, exploration, episodes.

Public entry points (one per capability)::

    build_scene(env, seed=None) -> Scene              # scenes/; Scene.save(dir) / Scene.load(dir)
    Renderer(scene, CameraConfig(...)).render(T)      # render.py
    OccupancyGrid.from_scene(scene, robot_radius)     # occupancy.py
    RobotSim(grid, RobotConfig(...), start, rng)      # robot.py
    explore(scene, renderer, robot_cfg, grid, cfg)    # explore.py
    sample_episodes(grid, trials, min_geodesic, seed) # episodes.py
"""

from __future__ import annotations

from pipeline.sim.episodes import EpisodeSpec, sample_episodes
from pipeline.sim.errors import ConfigError, NoFreeSpaceError, SceneDefinitionError, SceneFileError, SimError
from pipeline.sim.explore import ExploreConfig, ExploreFrame, explore
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.render import CameraConfig, Renderer, RenderResult, ShadingConfig
from pipeline.sim.robot import RobotConfig, RobotSim, StepResult
from pipeline.sim.scenes import Scene, build_scene, load_mesh_scene

__all__ = [
    "CameraConfig",
    "ConfigError",
    "EpisodeSpec",
    "ExploreConfig",
    "ExploreFrame",
    "NoFreeSpaceError",
    "OccupancyGrid",
    "RenderResult",
    "Renderer",
    "RobotConfig",
    "RobotSim",
    "Scene",
    "SceneDefinitionError",
    "SceneFileError",
    "ShadingConfig",
    "SimError",
    "StepResult",
    "build_scene",
    "explore",
    "load_mesh_scene",
    "sample_episodes",
]
