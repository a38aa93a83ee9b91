"""The ``trackdata`` artefact: tracking drives in one training scene, every state labelled by the expert.

Topic ``/trackdata/summary`` (Scalars: frames, episodes, targets); the arrays as ``.npy`` sidecars
(:data:`ARRAYS`), read back by :func:`read_tracks`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.io.mcap_io import McapReader, McapWriter

TOPICS = {"/trackdata/summary": "gsplatvnm.Scalars"}


@dataclass(frozen=True)
class TrackData:
    """The labelled drives of one scene (F frames in E episodes, T target views).

    Attributes:
        frames: (F, H, W, 3) uint8 observations.
        poses: (F, 3) true planar poses.
        episode: (F,) int32 episode of each frame.
        actions: (F, 8, 2) float32 the expert's waypoints from each state (label units).
        target_steps: (F, M) float32 the expert's steps to each of its episode's targets (NaN past its count).
        target_passed: (F, M) bool whether each target is behind the robot.
        target_images: (T, H, W, 3) uint8 the target views; target_poses: (T, 3) their poses.
        target_episode: (T,) int32 episode of each target.
    """

    frames: NDArray[np.uint8]
    poses: NDArray[np.float64]
    episode: NDArray[np.int32]
    actions: NDArray[np.float32]
    target_steps: NDArray[np.float32]
    target_passed: NDArray[np.bool_]
    target_images: NDArray[np.uint8]
    target_poses: NDArray[np.float64]
    target_episode: NDArray[np.int32]


ARRAYS = tuple(f.name for f in fields(TrackData))


def write_tracks(ctx_path: Callable[[str], Path], w: McapWriter, data: TrackData) -> None:
    """Save each array as ``<name>.npy`` (``ctx_path(rel)`` gives the file's path in the output folder) and add it
    as a sidecar."""
    for name in ARRAYS:
        p = ctx_path(f"{name}.npy")
        np.save(p, getattr(data, name), allow_pickle=False)
        w.add_sidecar(f"{name}.npy", p, "application/x-npy")


def read_tracks(reader: McapReader) -> TrackData:
    """The arrays of an open ``trackdata`` artefact (sidecars verified).

    Raises:
        InputError: a sidecar is missing, altered or not a readable array.
    """
    out = {}
    for name in ARRAYS:
        p = reader.sidecar(f"{name}.npy")
        try:
            out[name] = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise InputError(f"{p}: unreadable array ({e})") from None
    return TrackData(**out)
