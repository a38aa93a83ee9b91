"""Write robot logs the way robots record them (ROS 1 bag, ROS 2 bag in MCAP or sqlite3), from the frames and
odometry of a simulated explore artefact: the ingested log must give that artefact back."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.geometry import camera_pose, quat_xyzw_from_matrix
from pipeline.io import messages as fx


def _types(ros1: bool) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _header(ts: Any, t_ns: int, frame: str, ros1: bool) -> Any:
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    stamp = Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)
    return Header(seq=0, stamp=stamp, frame_id=frame) if ros1 else Header(stamp=stamp, frame_id=frame)


def _pose_msgs(ts: Any, T: NDArray[np.float64]) -> tuple[Any, Any]:
    q = quat_xyzw_from_matrix(T[:3, :3])
    Q = ts.types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])
    return Q, T[:3, 3]


def write_log(path: Path, ex: Any, fmt: str, *, image: str = "compressed", odom: str = "topic",
              encoding: str = "bgr8", odom_hz: float = 10.0, extra_images: bool = True, mount: bool = True,
              cam_height: float = 0.4) -> Path:
    """Write ``ex`` (a :class:`pipeline.artefacts.explore.ExploreDB`) as a robot log.

    Args:
        path: the bag (``.bag``, ``.mcap`` or ``.db3`` by ``fmt``).
        fmt: ros1 | ros2-mcap | ros2-sqlite3.
        image: compressed (JPEG ``CompressedImage``) or raw (``Image`` in ``encoding``).
        odom: topic (``nav_msgs/Odometry`` on /odom), tf (``odom -> base_link`` on /tf) or none.
        odom_hz: odometry rate (poses interpolated between the frames).
        extra_images: also record a frame between each pair (the camera runs at 4 Hz, the DB samples 2 Hz).
        mount: publish the camera mount (base_link -> camera_optical) on /tf_static.
    """
    ros1 = fmt == "ros1"
    ts = _types(ros1)
    T_ = ts.types
    if ros1:
        from rosbags.rosbag1 import Writer as W1

        writer: Any = W1(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if fmt == "ros2-mcap"
                        else StoragePlugin.SQLITE3)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    t_off = 1_700_000_000_000_000_000  # a wall clock, as a robot's
    rgb, odo, t_ns, K = ex.rgb, ex.odom, ex.t_ns, ex.K
    h, w = rgb.shape[1:3]
    with writer:
        ctype = "sensor_msgs/msg/CompressedImage" if image == "compressed" else "sensor_msgs/msg/Image"
        kw = {"typestore": ts}
        c_img = writer.add_connection("/camera/image/compressed" if image == "compressed" else "/camera/image_raw",
                                      ctype, **kw)
        c_info = writer.add_connection("/camera/camera_info", "sensor_msgs/msg/CameraInfo", **kw)
        c_odom = writer.add_connection("/odom", "nav_msgs/msg/Odometry", **kw) if odom == "topic" else None
        c_tf = writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", **kw) if odom == "tf" else None
        c_static = writer.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", **kw) if mount else None
        rows: list[tuple[int, Any, bytes]] = []

        def tf_msg(t: int, parent: str, child: str, T: NDArray[np.float64]) -> Any:
            Q, p = _pose_msgs(ts, T)
            tr = T_["geometry_msgs/msg/Transform"](translation=T_["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
                                                   rotation=Q)
            st = T_["geometry_msgs/msg/TransformStamped"](header=_header(ts, t, parent, ros1), child_frame_id=child,
                                                          transform=tr)
            return T_["tf2_msgs/msg/TFMessage"](transforms=[st])

        if c_static is not None:
            T_base_cam = camera_pose(0.0, 0.0, 0.0, cam_height)
            rows.append((t_off, c_static, ser(tf_msg(t_off, "base_link", "camera_optical", T_base_cam),
                                              "tf2_msgs/msg/TFMessage")))
        dt = np.float64(1e9 / odom_hz)
        t_od = np.arange(int(t_ns[0]), int(t_ns[-1]) + 1, dt).astype(np.int64)
        yaw = np.unwrap(odo[:, 2])
        for t in t_od:
            x, y = np.interp(t, t_ns, odo[:, 0]), np.interp(t, t_ns, odo[:, 1])
            th = float(np.interp(t, t_ns, yaw))
            T = np.eye(4)
            T[:2, :2] = [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
            T[:2, 3] = [x, y]
            tt = int(t) + t_off
            if c_odom is not None:
                Q, p = _pose_msgs(ts, T)
                pose = T_["geometry_msgs/msg/Pose"](position=T_["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=0.0),
                                                    orientation=Q)
                pwc = T_["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
                z3 = T_["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
                tw = T_["geometry_msgs/msg/TwistWithCovariance"](twist=T_["geometry_msgs/msg/Twist"](linear=z3,
                                                                                                     angular=z3),
                                                                  covariance=np.zeros(36))
                m = T_["nav_msgs/msg/Odometry"](header=_header(ts, tt, "odom", ros1), child_frame_id="base_link",
                                                pose=pwc, twist=tw)
                rows.append((tt, c_odom, ser(m, "nav_msgs/msg/Odometry")))
            elif c_tf is not None:
                rows.append((tt, c_tf, ser(tf_msg(tt, "odom", "base_link", T), "tf2_msgs/msg/TFMessage")))
        frames = [(int(t), rgb[i]) for i, t in enumerate(t_ns)]
        if extra_images:
            frames += [(int(t) + 250_000_000, rgb[i]) for i, t in enumerate(t_ns[:-1])]
        for t, im in sorted(frames, key=lambda f: f[0]):
            tt = t + t_off
            hd = _header(ts, tt, "camera_optical", ros1)
            if image == "compressed":
                m = T_["sensor_msgs/msg/CompressedImage"](header=hd, format="jpeg",
                                                          data=np.frombuffer(fx.encode_jpeg(im, 95), np.uint8))
            else:
                px = im[:, :, ::-1] if encoding.startswith("bgr") else im
                m = T_["sensor_msgs/msg/Image"](header=hd, height=h, width=w, encoding=encoding, is_bigendian=0,
                                                step=w * 3, data=np.ascontiguousarray(px).reshape(-1))
            rows.append((tt, c_img, ser(m, ctype)))
            roi = T_["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
            P = np.concatenate([K, np.zeros((3, 1))], axis=1).reshape(-1)
            info_kw = ({"D": np.zeros(5), "K": K.reshape(-1), "R": np.eye(3).reshape(-1), "P": P} if ros1 else
                       {"d": np.zeros(5), "k": K.reshape(-1), "r": np.eye(3).reshape(-1), "p": P})
            info = T_["sensor_msgs/msg/CameraInfo"](header=hd, height=h, width=w, distortion_model="plumb_bob",
                                                    binning_x=0, binning_y=0, roi=roi, **info_kw)
            rows.append((tt, c_info, ser(info, "sensor_msgs/msg/CameraInfo")))
        for t, conn, data in sorted(rows, key=lambda r: r[0]):
            writer.write(conn, t, data)
    return path
