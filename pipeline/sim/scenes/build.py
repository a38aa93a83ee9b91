"""The entry point :func:`build_scene`: an env name gives a procedural scene, a mesh path an imported one."""

from __future__ import annotations

from pathlib import Path

from pipeline.sim.scenes.meshio import MESH_SUFFIXES, load_mesh_scene
from pipeline.sim.scenes.model import Scene
from pipeline.sim.scenes.procedural import build_procedural_scene


def build_scene(env: str, seed: int | None = None, definitions_dir: Path | None = None,
                floor_z: float | None = None, up_axis: str = "auto") -> Scene:
    """Build a scene from an env name or a mesh path.

    Args:
        env: ``tiny|small|medium|large|train-<k>`` or a path to a ``.glb/.gltf/.obj/.ply`` mesh.
        seed: overrides the definition's seed (furniture and textures change, the room layout does not,
            except for ``train-<k>`` whose layout also derives from its seed base). Ignored for meshes.
        definitions_dir: folder of the TOML definitions (default ``datasets/scenes``).
        floor_z, up_axis: meshes only (:func:`~pipeline.sim.scenes.meshio.load_mesh_scene`).

    Returns:
        The scene; the same (env, seed) always gives identical arrays.

    Raises:
        SceneDefinitionError: unknown env or invalid definition.
        SceneFileError: unreadable mesh file.
    """
    if env.lower().endswith(MESH_SUFFIXES):
        return load_mesh_scene(Path(env), floor_z=floor_z, up_axis=up_axis)
    return build_procedural_scene(env, seed, definitions_dir)
