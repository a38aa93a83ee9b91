"""What a recorded log holds once read: camera frames, intrinsics, planar odometry and the camera mount.

Everything is in the log's own clock (header stamps where a message has one, else its log time) and its
odometry frame, which becomes the pipeline's world frame: a real log has no ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class LogConfig:
    """How a log is read and sampled.

    Attributes:
        image_topic: the camera topic ('' detects the only ``CompressedImage`` / ``Image`` topic).
        camera_info_topic: the intrinsics topic ('' detects: ``<image namespace>/camera_info``, else the only
            ``CameraInfo`` / ``foxglove.CameraCalibration`` topic).
        odom_topic: the odometry topic ('' detects the only ``nav_msgs/Odometry`` / ``foxglove.Odometry`` topic;
            without one, odometry comes from TF ``odom_frame`` -> ``base_frame``).
        odom_frame, base_frame: TF frames of the odometry ('' detects from the Odometry or TF messages).
        period_s: sampling period of the frames (the explore stage records one frame every 0.5 s).
        start_s: skip this much of the log's beginning (s).
        max_frames: stop after this many frames (0: all).
        max_gap_s: a frame further than this from the nearest odometry sample is dropped.
    """

    image_topic: str = ""
    camera_info_topic: str = ""
    odom_topic: str = ""
    odom_frame: str = ""
    base_frame: str = ""
    period_s: float = 0.5
    start_s: float = 0.0
    max_frames: int = 0
    max_gap_s: float = 0.25


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the log's camera.

    Attributes:
        K: (3, 3) camera matrix (pixels of ``width`` x ``height``).
        width, height: image size (px).
        distortion_model: the CameraInfo's model ('' when the log has none).
        distortion: its coefficients (all zero: none).
        frame_id: the camera's TF frame (optical: x right, y down, z forward).
    """

    K: F64
    width: int
    height: int
    distortion_model: str = ""
    distortion: tuple[float, ...] = ()
    frame_id: str = ""


@dataclass
class RecordedLog:
    """A sampled log, ready to become an explore artefact.

    Attributes:
        path: the log read.
        kind: ``ros1``, ``ros2`` or ``foxglove``.
        image_topic, camera_info_topic, odom_topic: the topics used.
        intrinsics: of the camera.
        t_ns: (N,) int64 stamps of the sampled frames.
        rgb: N frames, (H, W, 3) uint8 each.
        odom: (N, 3) planar odometry (x, y, yaw) interpolated at the frames' stamps.
        T_base_cam: (4, 4) camera pose in the base frame (from static TF), or None when the log has none.
        notes: what was assumed or dropped, one line each (printed by the stage).
    """

    path: str
    kind: str
    image_topic: str
    camera_info_topic: str
    odom_topic: str
    intrinsics: Intrinsics
    t_ns: NDArray[np.int64]
    rgb: list[NDArray[np.uint8]]
    odom: F64
    T_base_cam: F64 | None = None
    notes: list[str] = field(default_factory=list)


def yaw_from_quat(x: float, y: float, z: float, w: float) -> float:
    """Heading (rad, about +z) of a quaternion (x, y, z, w)."""
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def interpolate_odometry(t_odom: NDArray[np.int64], xyyaw: F64, t: NDArray[np.int64],
                         max_gap_ns: int) -> tuple[F64, NDArray[np.bool_]]:
    """Planar odometry at stamps ``t``: linear in x, y and the unwrapped yaw.

    Args:
        t_odom: (M,) increasing odometry stamps (ns).
        xyyaw: (M, 3) odometry poses.
        t: (N,) query stamps (ns).
        max_gap_ns: a query further than this from every odometry sample is invalid.

    Returns:
        ``((N, 3) poses, (N,) valid)``.
    """
    order = np.argsort(t_odom, kind="stable")
    to, p = t_odom[order].astype(np.float64), xyyaw[order]
    yaw = np.unwrap(p[:, 2])
    tq = t.astype(np.float64)
    out = np.stack([np.interp(tq, to, p[:, 0]), np.interp(tq, to, p[:, 1]), np.interp(tq, to, yaw)], axis=1)
    out[:, 2] = (out[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
    j = np.clip(np.searchsorted(to, tq), 1, max(1, len(to) - 1))
    near = np.minimum(np.abs(tq - to[j - 1]), np.abs(tq - to[np.minimum(j, len(to) - 1)]))
    inside = (tq >= to[0] - max_gap_ns) & (tq <= to[-1] + max_gap_ns)
    return out, inside & (near <= max_gap_ns)
