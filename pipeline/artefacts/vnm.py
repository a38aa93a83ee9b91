"""The ``vnm`` artefact: a NoMaD checkpoint (sidecar ``nomad.pt``), ``/vnm/info`` (summary), ``/vnm/train`` (the
training curve, when trained) and metadata ``gsplatvnm.vnm`` (model config, metres per waypoint unit,
provenance)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.errors import InputError
from pipeline.io.mcap_io import McapReader, McapWriter, timestamp
from pipeline.io.schemas import pb

if TYPE_CHECKING:
    from pipeline.core.stage import Artefact
    from pipeline.vnm.model import NoMaD

TOPICS = {"/vnm/info": "gsplatvnm.Scalars"}
METADATA = "gsplatvnm.vnm"
CHECKPOINT_SIDECAR = "nomad.pt"


@dataclass(frozen=True)
class LoadedVnm:
    """A ``vnm`` artefact opened for navigation: the model (eval mode) and its waypoint scale."""

    model: NoMaD
    metres_per_unit: float
    checkpoint: Path


def write_vnm(w: McapWriter, checkpoint: Path, info: Mapping[str, float], curve: Sequence[Any],
              metadata: Mapping[str, Any]) -> None:
    """A vnm artefact: the checkpoint sidecar, the summary, the training curve (rows with ``step``, ``loss``,
    ``dist_loss``, ``diffusion_loss``, ``lr``) and the metadata (``model_config``, ``metres_per_unit``, ...)."""
    w.add_sidecar(CHECKPOINT_SIDECAR, checkpoint, "application/x-pytorch")
    w.write("/vnm/info", pb.Scalars(timestamp=timestamp(0), step=len(curve), values=dict(info)), 0)
    for row in curve:
        t = row.step * 1_000_000
        w.write("/vnm/train", pb.Scalars(timestamp=timestamp(t), step=row.step,
                                         values={"loss": row.loss, "dist_loss": row.dist_loss,
                                                 "diffusion_loss": row.diffusion_loss, "lr": row.lr}), t)
    w.add_metadata(METADATA, metadata)


def load_vnm(art: Artefact) -> LoadedVnm:
    """Load the NoMaD model of a ``vnm`` artefact (sidecar verified, strict key check).

    Raises:
        InputError: the sidecar or its metadata is missing or unusable.
    """
    from pipeline.vnm.errors import CheckpointError
    from pipeline.vnm.model import load_checkpoint

    with McapReader(art.mcap, TOPICS) as r:
        path = r.sidecar(CHECKPOINT_SIDECAR)
        meta = r.metadata().get(METADATA)
    if meta is None or "metres_per_unit" not in meta:
        raise InputError(f"{art.mcap}: metadata record {METADATA!r} with metres_per_unit is missing")
    try:
        model = load_checkpoint(path)
    except CheckpointError as e:
        raise InputError(f"{art.mcap}: {e}") from None
    return LoadedVnm(model=model, metres_per_unit=float(json.loads(meta["metres_per_unit"])), checkpoint=path)
