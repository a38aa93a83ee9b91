"""ROS 1 bags and ROS 2 bags (sqlite3 or MCAP storage), read with ``rosbags``.

Messages: ``sensor_msgs/CompressedImage`` or ``sensor_msgs/Image`` (camera), ``sensor_msgs/CameraInfo``,
``nav_msgs/Odometry``, ``tf2_msgs/TFMessage`` (``/tf``, ``/tf_static``). ROS 2 bags without embedded message
definitions are decoded with the Humble type store.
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
    "sensor_msgs/msg/CompressedImage": IMAGE,
    "sensor_msgs/msg/Image": IMAGE,
    "sensor_msgs/msg/CameraInfo": INFO,
    "nav_msgs/msg/Odometry": ODOM,
    "tf2_msgs/msg/TFMessage": TF,
}


def _stamp(msg: Any, log_ns: int) -> int:
    st = getattr(getattr(msg, "header", None), "stamp", None)
    if st is None:
        return log_ns
    ns = int(getattr(st, "sec", 0)) * 1_000_000_000 + int(getattr(st, "nanosec", 0))
    return ns or log_ns


def _field(msg: Any, *names: str) -> Any:
    for n in names:  # ROS 2 spells CameraInfo's matrices k, d; ROS 1 K, D
        if hasattr(msg, n):
            return getattr(msg, n)
    raise AttributeError(names[0])


def _transform(tr: Any) -> F64:
    out = np.eye(4)
    out[:3, :3] = matrix_from_quat_xyzw(np.array([tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w]))
    out[:3, 3] = [tr.translation.x, tr.translation.y, tr.translation.z]
    return out


def _event(role: str, topic: str, msgtype: str, msg: Any, log_ns: int, where: str, static: bool) -> Event:
    t = _stamp(msg, log_ns)
    frame = str(getattr(getattr(msg, "header", None), "frame_id", "") or "")
    if role == IMAGE:
        if msgtype.endswith("CompressedImage"):
            data = msg.data
            return Event(IMAGE, topic, t, frame, image=lambda: decode_compressed(data, where))
        w, h, step, enc, data = int(msg.width), int(msg.height), int(msg.step), str(msg.encoding), msg.data
        return Event(IMAGE, topic, t, frame, image=lambda: decode_raw(data, w, h, step, enc, where))
    if role == INFO:
        K = np.asarray(_field(msg, "k", "K"), dtype=np.float64).reshape(3, 3)
        d = tuple(float(v) for v in np.asarray(_field(msg, "d", "D"), dtype=np.float64).reshape(-1))
        return Event(INFO, topic, t, frame, intrinsics=Intrinsics(K, int(msg.width), int(msg.height),
                                                               str(msg.distortion_model), d, frame))
    if role == ODOM:
        p = msg.pose.pose
        yaw = yaw_from_quat(p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w)
        return Event(ODOM, topic, t, frame, pose=(float(p.position.x), float(p.position.y), yaw),
                     child=str(msg.child_frame_id))
    rows = [(str(ts.header.frame_id).lstrip("/"), str(ts.child_frame_id).lstrip("/"), _transform(ts.transform),
             static) for ts in msg.transforms]
    return Event(TF, topic, t, frame, transforms=rows)


def read_ros(path: Path, cfg: LogConfig) -> RecordedLog:
    """Read and sample a ROS 1 bag (``.bag``) or a ROS 2 bag (its folder, ``.db3`` or ``.mcap`` file).

    Raises:
        LogError: unreadable bag, missing topics, an unknown image encoding (names the topic).
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    kind = "ros1" if path.suffix == ".bag" else "ros2"
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as e:  # noqa: BLE001 - rosbags raises its own and sqlite/OS errors: one line
        raise LogError(f"{path}: not a readable {kind.upper()} bag ({type(e).__name__}: {str(e)[:160]})") from None
    try:
        topics = [Topic(name, info.msgtype or "", ROLES.get(info.msgtype or "", ""), int(info.msgcount))
                  for name, info in reader.topics.items()]

        def events(names: Sequence[str]) -> Iterator[Event]:
            conns = [c for c in reader.connections if c.topic in set(names)]
            it = reader.messages(connections=conns)
            while True:
                try:
                    conn, log_ns, raw = next(it)
                except StopIteration:
                    return
                except Exception as e:  # noqa: BLE001 - a damaged bag: one line
                    raise LogError(f"{path}: unreadable message data ({type(e).__name__}: {str(e)[:160]})") \
                        from None
                role = ROLES[conn.msgtype]
                where = f"{path}: topic '{conn.topic}'"
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    yield _event(role, conn.topic, conn.msgtype, msg, int(log_ns), where,
                                 conn.topic.endswith("tf_static"))
                except LogError:
                    raise
                except Exception as e:  # noqa: BLE001 - a message that does not decode: one line
                    raise LogError(f"{where}: message does not decode ({type(e).__name__}: {str(e)[:120]})") \
                        from None

        return assemble(str(path), kind, topics, events, cfg)
    finally:
        reader.close()
