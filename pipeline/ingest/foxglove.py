"""Foxglove-protobuf MCAP logs (what Foxglove's bridge records, and the pipeline's own explore artefacts).

Messages: ``foxglove.CompressedImage`` / ``foxglove.RawImage``, ``foxglove.CameraCalibration``,
``foxglove.Odometry`` or ``foxglove.PoseInFrame`` (odometry), ``foxglove.FrameTransform(s)`` (TF).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.geometry import matrix_from_quat_xyzw
from pipeline.ingest.core import IMAGE, INFO, ODOM, TF, Event, Topic, assemble, decode_compressed, decode_raw
from pipeline.ingest.errors import LogError
from pipeline.ingest.model import F64, Intrinsics, LogConfig, RecordedLog, yaw_from_quat

ROLES = {
    "foxglove.CompressedImage": IMAGE,
    "foxglove.RawImage": IMAGE,
    "foxglove.CameraCalibration": INFO,
    "foxglove.Odometry": ODOM,
    "foxglove.PoseInFrame": ODOM,
    "foxglove.FrameTransform": TF,
    "foxglove.FrameTransforms": TF,
}


def _ns(ts: Any, log_ns: int) -> int:
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos) or log_ns


def _matrix(tr: Any, rot: Any) -> F64:
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat_xyzw(np.array([rot.x, rot.y, rot.z, rot.w]))
    T[:3, 3] = [tr.x, tr.y, tr.z]
    return T


def _event(role: str, topic: str, schema: str, msg: Any, log_ns: int, where: str) -> Event:
    t = _ns(msg.timestamp, log_ns)
    frame = str(getattr(msg, "frame_id", "") or getattr(msg, "parent_frame_id", ""))
    if role == IMAGE:
        if schema == "foxglove.CompressedImage":
            data = msg.data
            return Event(IMAGE, topic, t, frame, image=lambda: decode_compressed(data, where))
        w, h, step, enc, data = int(msg.width), int(msg.height), int(msg.step), str(msg.encoding), msg.data
        return Event(IMAGE, topic, t, frame, image=lambda: decode_raw(data, w, h, step, enc, where))
    if role == INFO:
        K = np.asarray(msg.K, dtype=np.float64).reshape(3, 3)
        return Event(INFO, topic, t, frame, intrinsics=Intrinsics(K, int(msg.width), int(msg.height),
                                                               str(msg.distortion_model),
                                                               tuple(float(v) for v in msg.D), frame))
    if role == ODOM:
        p = msg.pose
        yaw = yaw_from_quat(p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w)
        return Event(ODOM, topic, t, frame, pose=(float(p.position.x), float(p.position.y), yaw),
                     child=str(getattr(msg, "body_frame_id", "")))
    trs = msg.transforms if schema == "foxglove.FrameTransforms" else [msg]
    rows = [(str(m.parent_frame_id), str(m.child_frame_id), _matrix(m.translation, m.rotation), False) for m in trs]
    return Event(TF, topic, t, frame, transforms=rows)


def read_foxglove(path: Path, cfg: LogConfig) -> RecordedLog:
    """Read and sample a Foxglove-protobuf MCAP.

    Raises:
        LogError: corrupt file, missing topics, an unknown image encoding (names the topic).
    """
    from pipeline.errors import InputError
    from pipeline.io.mcap_io import McapReader

    try:
        reader = McapReader(path)
    except InputError as e:
        raise LogError(str(e)) from None
    with reader:
        topics = [Topic(name, schema, ROLES.get(schema, ""), reader.counts.get(name, 0))
                  for name, schema in reader.topics.items()]
        schemas = dict(reader.topics)

        def events(names: Sequence[str]) -> Iterator[Event]:
            for log_ns, topic, msg in reader.merged(list(names)):
                yield _event(ROLES[schemas[topic]], topic, schemas[topic], msg, log_ns, f"{path}: topic '{topic}'")

        return assemble(str(path), "foxglove", topics, events, cfg)

