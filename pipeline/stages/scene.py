"""``scene``: build the environment (procedural or a user's mesh) and its traversability grid."""

from __future__ import annotations

import json
from dataclasses import dataclass

from pipeline.artefacts.scene import TOPICS, write_scene
from pipeline.config import check_range
from pipeline.core.stage import StageContext, stage
from pipeline.errors import ConfigError
from pipeline.io import messages as fx
from pipeline.io.mcap_io import timestamp
from pipeline.io.schemas import pb
from pipeline.stages.common import GRID_RESOLUTION, ROBOT_RADIUS, env_file_digest, is_mesh_path, scene_grid


@dataclass(frozen=True)
class SceneConfig:
    """Args:
    env: tiny|small|medium|large|train-<k> or a mesh path (.glb/.gltf/.obj/.ply).
    scene_seed: overrides the definition's seed (furniture and textures); None keeps it.
    robot_radius: robot radius (m) the traversability grid is inflated by.
    grid_resolution: cell size of the grid (m).
    floor_z: meshes: the floor's height (m, in the mesh's frame once turned z-up) instead of finding it (the
        lowest large upward-facing surface with free space above it).
    up_axis: meshes: auto (y for glTF, z otherwise) | z | y.
    """

    env: str = "small"
    scene_seed: int | None = None
    robot_radius: float = ROBOT_RADIUS
    grid_resolution: float = GRID_RESOLUTION
    floor_z: float | None = None
    up_axis: str = "auto"

    def __post_init__(self) -> None:
        from pipeline.sim.scenes import UP_AXES

        check_range("scene", "robot_radius", self.robot_radius, 0.01, 1.0)
        check_range("scene", "grid_resolution", self.grid_resolution, 0.005, 0.5)
        if self.up_axis not in UP_AXES:
            raise ConfigError(f"scene.up_axis: {self.up_axis!r} is not one of {', '.join(UP_AXES)}")
        if (self.floor_z is not None or self.up_axis != "auto") and not is_mesh_path(self.env):
            raise ConfigError(f"scene.floor_z / scene.up_axis apply to mesh files only, not env {self.env!r}")
        if not is_mesh_path(self.env):
            from pipeline.sim.scenes import load_definition

            try:
                load_definition(self.env)
            except ValueError as e:
                raise ConfigError(f"scene.env: {e}") from None


MESH_SCENE_MAX_TRIANGLES = 200_000


@stage("scene", config=SceneConfig, topics=TOPICS, code=("pipeline.sim",), libs=("numpy", "open3d"),
       external=lambda cfg: env_file_digest(cfg.env),
       description="build the scene (mesh + texture sidecars), its occupancy grid and metadata")
def scene_stage(ctx: StageContext, cfg: SceneConfig) -> None:
    from pipeline.sim.scenes import build_scene

    scene = build_scene(cfg.env, cfg.scene_seed, floor_z=cfg.floor_z, up_axis=cfg.up_axis)
    for warning in scene.info.get("warnings", []):
        ctx.log(f"warning: {cfg.env}: {warning}")
    paths = scene.save(ctx.path("scene/x").parent)
    grid = scene_grid(scene, cfg.robot_radius, cfg.grid_resolution)
    meta = scene.metadata()
    (lo, hi) = meta["bounds"]
    rooms = [
        pb.Room(name=str(r.get("name", "")), polygon_xy=[float(v) for xy in r.get("polygon", []) for v in xy],
                area_m2=float(r.get("area_m2", 0.0)), explorable=not r.get("no_explore", False))
        for r in meta.get("rooms", [])
    ]
    info = pb.SceneInfo(
        timestamp=timestamp(0), name=scene.name, seed=int(meta.get("seed", 0) or 0),
        area_m2=float(meta.get("area_m2", grid.free_area_m2())), rooms=rooms,
        bounds=pb.Bounds(min_x=lo[0], min_y=lo[1], min_z=lo[2], max_x=hi[0], max_y=hi[1], max_z=hi[2]),
        num_triangles=int(meta["num_triangles"]),
        extra_json=json.dumps({**meta, "free_area_m2": grid.free_area_m2(), "robot_radius": cfg.robot_radius},
                              sort_keys=True, separators=(",", ":")),
    )
    with ctx.writer() as w:
        write_scene(w, paths, info, grid.layers()["occupancy"], grid.origin, grid.resolution)
        if len(scene.triangles) <= MESH_SCENE_MAX_TRIANGLES:  # Foxglove's 3D panel: the mesh, cut below the ceiling
            w.write("/scene/mesh", fx.mesh_scene(scene.vertices, scene.triangles, 0, colors=scene.vertex_colors), 0)
        else:
            ctx.log(f"{scene.name}: {len(scene.triangles)} triangles: no /scene/mesh (more than "
                    f"{MESH_SCENE_MAX_TRIANGLES}; Foxglove gets the floor plan only)")
    ctx.log(f"{scene.name}: {info.area_m2:.1f} m2, {len(rooms)} rooms, {info.num_triangles} triangles, "
            f"free {grid.free_area_m2():.1f} m2")
