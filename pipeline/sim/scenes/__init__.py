"""Procedural indoor scenes (and user meshes) as textured triangle meshes with metadata.

Public entry point: :func:`build_scene`. Scene definitions live in ``datasets/scenes/<env>.toml``; the
families ``train-<k>`` (training) and ``val-<k>`` (validation: the same generator, disjoint seeds) are generated
from ``datasets/scenes/train.toml``. A path to a ``.glb/.gltf/.obj/.ply`` file loads a user mesh instead (glTF
files are converted from y-up to z-up; the floor is moved to z = 0).

By role:

* :mod:`~pipeline.sim.scenes.model`: :class:`Scene`, its folder format (``save`` / ``load``), :func:`scene_extent`;
* :mod:`~pipeline.sim.scenes.ply`: the ``mesh.ply`` of a saved scene;
* :mod:`~pipeline.sim.scenes.spec`: the TOML definitions and generated families (:func:`load_definition`);
* :mod:`~pipeline.sim.scenes.procedural`: the builder of procedural scenes;
* :mod:`~pipeline.sim.scenes.meshio`: user mesh import (:func:`load_mesh_scene`, :func:`find_floor`);
* :mod:`~pipeline.sim.scenes.build`: :func:`build_scene`, which picks one of the two.
"""

from pipeline.sim.scenes.build import build_scene
from pipeline.sim.scenes.meshio import FLOOR_BIN_M, MESH_SUFFIXES, UP_AXES, find_floor, load_mesh_scene
from pipeline.sim.scenes.model import SCENE_FORMAT, Scene, scene_extent
from pipeline.sim.scenes.procedural import build_procedural_scene
from pipeline.sim.scenes.spec import (
    DEFAULT_DEFINITIONS_DIR,
    GENERATED_FAMILIES,
    SceneDefinition,
    generated_family,
    load_definition,
)

__all__ = [
    "DEFAULT_DEFINITIONS_DIR",
    "FLOOR_BIN_M",
    "GENERATED_FAMILIES",
    "MESH_SUFFIXES",
    "SCENE_FORMAT",
    "UP_AXES",
    "Scene",
    "SceneDefinition",
    "build_procedural_scene",
    "build_scene",
    "find_floor",
    "generated_family",
    "load_definition",
    "load_mesh_scene",
    "scene_extent",
]
