"""Artefact contracts: one module per artefact kind, the only way stages talk to each other.

Each module holds its kind's topics (``TOPICS``: ``{topic: schema name}``, checked when written and read), its
sidecar names, the writers a producing stage uses, and readers that return typed dataclasses (or protobuf
messages of the declared schemas). Stages import these modules and the libraries (``pipeline.sim``, ``sfm``,
``splat``, ``nav``, ``vnm``, ``baselines``), never another stage (``tests/stages/test_layering.py``), so a
stage's cache key covers only the code it can execute.

=============  ==========================================================================================
kind           module
=============  ==========================================================================================
scene          :mod:`pipeline.artefacts.scene` (mesh/texture sidecars, occupancy grid, ``SceneInfo``)
explore        :mod:`pipeline.artefacts.explore` (the image DB: images, calibration, poses, odometry)
episodes       :mod:`pipeline.artefacts.episodes` (start/goal poses and images)
sfm            :mod:`pipeline.artefacts.sfm` (COLMAP poses, points, Sim(3) alignments)
splat          :mod:`pipeline.artefacts.splat` (3DGS PLY sidecar, training cameras and intrinsics)
localize       :mod:`pipeline.artefacts.localize` (start/goal pose estimates)
plan           :mod:`pipeline.artefacts.plan` (A* paths)
targets        :mod:`pipeline.artefacts.targets` (target view sequences and the method that made them)
vnm            :mod:`pipeline.artefacts.vnm` (the NoMaD checkpoint)
trackdata      :mod:`pipeline.artefacts.trackdata` (expert tracking drives for training)
rollout        :mod:`pipeline.artefacts.rollout` (closed-loop steps and outcomes)
evaluate       :mod:`pipeline.artefacts.evaluate` (per-episode evaluation rows)
tracking       :mod:`pipeline.artefacts.tracking` (the tracking benchmark's summary)
=============  ==========================================================================================
"""

from __future__ import annotations

from collections.abc import Mapping
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pipeline.core.stage import Artefact


def recorded_config(art: Artefact, **library: type) -> Any:
    """The config an artefact was made with, as recorded in its manifest, as a read-only attribute view (nested
    tables nested): how a stage uses another stage's settings without importing that stage. ``library`` names
    nested tables to rebuild as the given library config dataclasses (``search=PoseSearchConfig``), so that the
    library code gets the typed configs it expects.

    Raises:
        ConfigError: a rebuilt table has a field its class does not have, or an invalid value.
    """
    from pipeline.config import config_from_dict

    def view(d: Mapping[str, Any]) -> SimpleNamespace:
        return SimpleNamespace(**{k: view(v) if isinstance(v, Mapping) else v for k, v in d.items()})

    data = art.manifest.get("components", {}).get("config", {})
    out = view(data)
    for name, cls in library.items():
        setattr(out, name, config_from_dict(cls, data.get(name, {}), f"{art.stage}.{name}"))
    return out
