"""The ``episodes`` artefact: navigation trials (start/goal poses) and the start and goal images.

Images carry frame id ``episode/<index>``; with the user's two images (no scene) the poses are NaN and metadata
``gsplatvnm.episodes`` says so.
"""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from numpy.typing import NDArray

from pipeline.artefacts import camera
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, McapWriter, timestamp
from pipeline.io.schemas import pb

TOPICS = {
    "/episodes": "gsplatvnm.Episode",
    "/episodes/start_image": "foxglove.CompressedImage",
    "/episodes/goal_image": "foxglove.CompressedImage",
    camera.TOPIC: camera.SCHEMA,
}
METADATA = "gsplatvnm.episodes"
ROLES = ("start", "goal")


def read_episodes(reader: McapReader) -> list[pb.Episode]:
    """The Episode messages, in file order."""
    return reader.read_all("/episodes", pb.Episode)


def image_messages(reader: McapReader, role: str) -> dict[int, CompressedImage]:
    """The compressed ``start`` or ``goal`` images by episode index (undecoded)."""
    return {int(m.frame_id.split("/")[1]): m for m in reader.read_all(f"/episodes/{role}_image", CompressedImage)}


def read_images(reader: McapReader, role: str) -> dict[int, NDArray[np.uint8]]:
    """The decoded (H, W, 3) ``start`` or ``goal`` images by episode index."""
    return {e: fx.decode_image(m, f"{reader.path}: topic '/episodes/{role}_image'")
            for e, m in image_messages(reader, role).items()}


def write_episode(w: McapWriter, ep: pb.Episode, start_rgb: NDArray[np.uint8], goal_rgb: NDArray[np.uint8]) -> None:
    """One episode and its two images (PNG) at ``ep.index`` seconds."""
    t = int(ep.index) * 1_000_000_000
    ep.timestamp.CopyFrom(timestamp(t))
    w.write("/episodes", ep, t)
    for role, rgb in (("start", start_rgb), ("goal", goal_rgb)):
        w.write(f"/episodes/{role}_image", fx.compressed_image(fx.encode_png(rgb), "png", t, f"episode/{ep.index}"),
                t)
