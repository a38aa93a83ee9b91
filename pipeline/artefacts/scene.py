"""The ``scene`` artefact: the environment's mesh, texture and definition (sidecars), its occupancy grid and
``SceneInfo``."""

from __future__ import annotations

from typing import TYPE_CHECKING

from pipeline.errors import InputError
from pipeline.io.mcap_io import McapReader
from pipeline.io.schemas import pb

if TYPE_CHECKING:
    from pipeline.core.stage import Artefact
    from pipeline.sim.scenes import Scene

TOPICS = {"/scene/info": "gsplatvnm.SceneInfo", "/scene/occupancy": "foxglove.Grid"}
FILES = ("scene.json", "mesh.ply", "texture.png")
LARGE_ENV_RADIUS = 1.0  # paper: 1.0 m on skokloster-castle (our `large`), 0.5 m elsewhere
DEFAULT_RADIUS = 0.5


def load_scene(art: Artefact) -> Scene:
    """The :class:`~pipeline.sim.scenes.Scene` stored in a ``scene`` artefact (sidecars verified).

    Raises:
        InputError: a sidecar is missing, altered or unusable.
    """
    from pipeline.sim.scenes import Scene

    with art.open() as r:
        for name in FILES:
            r.sidecar(name)
    try:
        return Scene.load(art.dir / "scene")
    except ValueError as e:
        raise InputError(f"{art.mcap}: scene sidecars unusable: {e}") from None


def scene_name(reader: McapReader) -> str:
    """The scene's name (``SceneInfo.name``: ``small``, ``train-3``, a mesh's stem, ...)."""
    return str(reader.first("/scene/info", pb.SceneInfo).name)


def success_radius(env_name: str | None, configured: float | None) -> float:
    """The success radius: the configured one, else the paper's: 1.0 m on ``large``, 0.5 m elsewhere (and
    without a scene, ``env_name`` None)."""
    if configured is not None:
        return float(configured)
    return LARGE_ENV_RADIUS if env_name == "large" else DEFAULT_RADIUS
