"""The ``targets`` artefact: the point-of-view image sequences the VNM follows, one per episode, ending with the
goal image, and the method that made them.

Topics: ``/targets/plan`` (Plan per episode, the method's own frame), ``/targets/plan_world`` (the same poses in
the simulator's world; its last pose is the final target node VF-SR measures), ``/targets/images``
(CompressedImage, frame id ``episode/<i>/<k>``), ``/targets/localization`` (where the method believes start and
goal are, scored for PE-SR), ``/targets/path`` and ``/targets/scene`` (Foxglove-native copies of the world plan).
Metadata ``gsplatvnm.targets``: ``method`` and ``storage_bytes`` (the map the method needs at run time, the
paper's Table II), so that downstream stages read them from here instead of from a parameter that must match.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, McapWriter, timestamp
from pipeline.io.schemas import pb

TOPICS = {"/targets/plan": "gsplatvnm.Plan", "/targets/plan_world": "gsplatvnm.Plan",
          "/targets/images": "foxglove.CompressedImage", "/targets/localization": "gsplatvnm.PoseEstimate",
          "/targets/path": "foxglove.PosesInFrame", "/targets/scene": "foxglove.SceneUpdate"}
METADATA = "gsplatvnm.targets"
ITG_GRAPH = "itg.bin"


@dataclass(frozen=True)
class TargetSequence:
    """The targets of one episode: images (M, H, W, 3) uint8 and their poses (M, 3); ok=False if none."""

    images: NDArray[np.uint8]
    poses: NDArray[np.float64]
    ok: bool
    reason: str


@dataclass(frozen=True)
class TargetsInfo:
    """What the targets artefact says about itself (metadata ``gsplatvnm.targets``).

    Attributes:
        method: the method that made the targets (:mod:`pipeline.methods`).
        storage_bytes: bytes of the map the method needs at run time (splat PLY, DB images (+ graph), 0).
    """

    method: str
    storage_bytes: int


def target_time(episode: int, k: int) -> int:
    """The log time (ns) of target ``k`` of ``episode``."""
    return (episode * 100_000 + k) * 1_000_000


def write_info(w: McapWriter, info: TargetsInfo) -> None:
    """The artefact's :class:`TargetsInfo` (metadata)."""
    w.add_metadata(METADATA, {"method": info.method, "storage_bytes": info.storage_bytes})


def read_info(reader: McapReader) -> TargetsInfo:
    """The :class:`TargetsInfo` of an open targets artefact.

    Raises:
        InputError: the metadata record is missing or malformed.
    """
    meta = reader.metadata().get(METADATA) or {}
    try:
        return TargetsInfo(method=meta["method"], storage_bytes=int(json.loads(meta["storage_bytes"])))
    except (KeyError, ValueError, TypeError):
        raise InputError(f"{reader.path}: metadata record {METADATA!r} (method, storage_bytes) is missing or "
                         "malformed") from None


def write_plan(w: McapWriter, episode: int, poses: NDArray[np.float64], ok: bool, reason: str, method: str,
               world: NDArray[np.float64] | None = None) -> None:
    """``/targets/plan`` (the method's own frame) and ``/targets/plan_world`` (``world``, default the same), and
    their Foxglove-native copies."""
    for topic, p in (("/targets/plan", poses), ("/targets/plan_world", poses if world is None else world)):
        length = float(np.sum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))) if len(p) > 1 else 0.0
        msg = pb.Plan(timestamp=timestamp(target_time(episode, 0)), episode=episode, ok=ok, reason=reason,
                      method=method, length_m=length,
                      poses=[pb.Pose2D(x=float(x), y=float(y), yaw=float(a)) for x, y, a in p])
        w.write(topic, msg, target_time(episode, 0))
    # Foxglove-native copies of the world-frame plan: its 3D panel draws PosesInFrame and SceneUpdate.
    wp = poses if world is None else world
    t = target_time(episode, 0)
    w.write("/targets/path", fx.poses_in_frame(wp, t, "world"), t)
    w.write("/targets/scene", fx.episode_scene(f"episode/{episode}", t, None, None, [(wp[:, :2], fx.PLAN_COLOR)]), t)


def write_image(w: McapWriter, episode: int, k: int, data: bytes, fmt: str) -> None:
    """Target ``k`` of ``episode`` (already encoded ``data`` in ``fmt``)."""
    t = target_time(episode, k)
    w.write("/targets/images", fx.compressed_image(data, fmt, t, f"episode/{episode}/{k}"), t)


def write_rendered(w: McapWriter, episode: int, images: NDArray[np.uint8] | list[NDArray[np.uint8]]) -> None:
    """Rendered targets 0 .. M-1 of ``episode`` (PNG)."""
    for k, rgb in enumerate(images):
        write_image(w, episode, k, fx.encode_png(rgb), "png")


def write_goal(w: McapWriter, episode: int, k: int, goal_msg: CompressedImage) -> None:
    """The episode's goal image as its last target ``k`` (as in the paper: I_0 ... I_{M-1}, then the goal)."""
    write_image(w, episode, k, goal_msg.data, goal_msg.format)


def read_targets(reader: McapReader) -> dict[int, TargetSequence]:
    """Target sequences by episode index (images in order, ending with the goal image)."""
    plans = {p.episode: p for p in reader.read_all("/targets/plan", pb.Plan)}
    images: dict[int, list[NDArray[np.uint8]]] = {e: [] for e in plans}
    for m in reader.read_all("/targets/images", CompressedImage):
        e = int(m.frame_id.split("/")[1])
        images.setdefault(e, []).append(fx.decode_image(m, f"{reader.path}: topic '/targets/images'"))
    out = {}
    for e, p in plans.items():
        poses = np.array([[q.x, q.y, q.yaw] for q in p.poses], dtype=np.float64).reshape(-1, 3)
        ims = np.stack(images[e]) if images.get(e) else np.zeros((0, 1, 1, 3), np.uint8)
        out[e] = TargetSequence(images=ims, poses=poses, ok=p.ok and len(ims) > 0, reason=p.reason)
    return out


def final_nodes(reader: McapReader) -> dict[int, tuple[float, float]]:
    """The final target node's world position per episode with targets (``/targets/plan_world``: VF-SR)."""
    return {p.episode: (p.poses[-1].x, p.poses[-1].y)
            for p in reader.read_all("/targets/plan_world", pb.Plan) if p.ok and len(p.poses)}
