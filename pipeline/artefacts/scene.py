"""The ``scene`` artefact: the environment's mesh, texture and definition (sidecars), its occupancy grid and
``SceneInfo``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, McapWriter
from pipeline.io.schemas import pb

if TYPE_CHECKING:
    from pipeline.core.stage import Artefact
    from pipeline.sim.scenes import Scene

TOPICS = {"/scene/info": "gsplatvnm.SceneInfo", "/scene/occupancy": "foxglove.Grid"}
FILES = ("scene.json", "mesh.ply", "texture.png")
_MEDIA = {"ply": "application/x-ply", "png": "image/png", "json": "application/json"}
LARGE_ENV_RADIUS = 1.0  # paper: 1.0 m on skokloster-castle (our `large`), 0.5 m elsewhere
DEFAULT_RADIUS = 0.5


def write_scene(w: McapWriter, files: Sequence[Path], info: pb.SceneInfo, occupancy: NDArray[np.uint8],
                origin: tuple[float, float], resolution: float) -> None:
    """The scene's sidecars (:data:`FILES`), its ``SceneInfo`` and its occupancy grid (world frame, uint8 cells)."""
    for p in files:
        if p.name not in FILES:
            raise ValueError(f"scene sidecar {p.name!r} is not one of {', '.join(FILES)}")
        w.add_sidecar(p.name, p, _MEDIA[p.suffix[1:]])
    w.write("/scene/info", info, 0)
    w.write("/scene/occupancy", fx.grid_u8(occupancy, origin, resolution, 0, "world"), 0)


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


def read_info(reader: McapReader) -> pb.SceneInfo:
    """The ``SceneInfo`` of an open scene artefact (name, rooms, bounds, areas)."""
    return reader.first("/scene/info", pb.SceneInfo)


def scene_name(reader: McapReader) -> str:
    """The scene's name (``SceneInfo.name``: ``small``, ``train-3``, a mesh's stem, ...)."""
    return str(read_info(reader).name)


def success_radius(env_name: str | None, configured: float | None) -> float:
    """The success radius: the configured one, else the paper's: 1.0 m on ``large``, 0.5 m elsewhere (and
    without a scene, ``env_name`` None)."""
    if configured is not None:
        return float(configured)
    return LARGE_ENV_RADIUS if env_name == "large" else DEFAULT_RADIUS
