"""Frames, poses and camera conventions shared by every stage.

Conventions (all stages, all artefacts):

* World frame: right-handed, metres, **z up**; the floor is the plane z = 0.
* Robot planar pose ``(x, y, yaw)``: position on the floor, yaw counter-clockwise from +x (radians).
  The robot frame has x forward, y left, z up.
* Camera frame: OpenCV (x right, y down, z forward). A camera is described by ``T_world_cam`` (4x4, maps
  camera coordinates to world coordinates) or its inverse ``T_cam_world`` ("viewmat", world -> camera).
* Intrinsics ``K`` (3x3) follow OpenCV: pixel (u, v) = (fx X/Z + cx, fy Y/Z + cy), (0, 0) = centre of the
  top-left pixel's corner convention used by open3d's ``create_rays_pinhole``.
* Quaternions in artefacts are ``(x, y, z, w)`` like Foxglove; gsplat-style tensors use ``(w, x, y, z)``
  and say so in their docstrings.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

# Rotation taking camera (OpenCV) axes to robot axes: cam z (forward) -> robot x, cam x (right) -> robot -y,
# cam y (down) -> robot -z.
R_ROBOT_CAM: F64 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def waypoint_reach(waypoints: ArrayLike) -> F64:
    """How far a waypoint set goes from the robot: the largest norm over its waypoints.

    A set whose reach is under a few centimetres is NoMaD's "stop" (its waypoints are positions, so an in-place turn
    looks the same); the navigator, the tracking report and the training data's stop mask share this test.

    Args:
        waypoints: (..., T, 2) waypoints in the robot frame.

    Returns:
        (...) reach, in the waypoints' unit.
    """
    return np.asarray(np.linalg.norm(np.asarray(waypoints, dtype=np.float64), axis=-1).max(axis=-1))


def wrap_angle(a: float | F64) -> float | F64:
    """Wrap an angle (or array of angles) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi if isinstance(a, np.ndarray) else (
        (a + math.pi) % (2.0 * math.pi) - math.pi
    )


def rotz(yaw: float) -> F64:
    """3x3 rotation about +z by ``yaw`` radians."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose2d_to_matrix(x: float, y: float, yaw: float, z: float = 0.0) -> F64:
    """4x4 ``T_world_robot`` of a planar pose lifted to height ``z``."""
    T = np.eye(4)
    T[:3, :3] = rotz(yaw)
    T[:3, 3] = (x, y, z)
    return T


def camera_pose(x: float, y: float, yaw: float, cam_height: float, pitch: float = 0.0) -> F64:
    """4x4 ``T_world_cam`` of a forward-looking camera on a robot at ``(x, y, yaw)``.

    Args:
        x, y, yaw: robot planar pose (m, m, rad).
        cam_height: optical centre height above the floor (m).
        pitch: downward tilt of the optical axis (rad, positive looks down).

    Returns:
        (4, 4) float64 camera-to-world transform, OpenCV camera axes.
    """
    T = pose2d_to_matrix(x, y, yaw, cam_height)
    c, s = math.cos(pitch), math.sin(pitch)
    # Rotation about the camera x axis (right) taking the forward axis (0, 0, 1) to (0, s, c): towards +y_cam,
    # which is down in OpenCV axes, so positive pitch looks down.
    R_pitch = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    T[:3, :3] = T[:3, :3] @ R_ROBOT_CAM @ R_pitch
    return T


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> F64:
    """4x4 ``T_world_cam`` (OpenCV axes) of a camera at ``eye`` looking at ``target``, image "up" towards ``up``.

    Args:
        eye: (3,) optical centre (m).
        target: (3,) point on the optical axis; not on the vertical through ``eye`` (the right axis is
            ``forward x up``).
        up: world direction that appears upwards in the image (world z by default).

    Returns:
        (4, 4) float64 camera-to-world transform: columns right, down, forward and the centre.
    """
    e = np.asarray(eye, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - e
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, dtype=np.float64))
    r /= np.linalg.norm(r)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, np.cross(f, r), f, e
    return T


def matrix_to_pose2d(T_world_cam: F64) -> tuple[float, float, float]:
    """Planar robot pose ``(x, y, yaw)`` of a forward camera pose (inverse of :func:`camera_pose`)."""
    fwd = T_world_cam[:3, 2]
    return float(T_world_cam[0, 3]), float(T_world_cam[1, 3]), math.atan2(fwd[1], fwd[0])


def intrinsics_from_fov(width: int, height: int, hfov_deg: float) -> F64:
    """Pinhole ``K`` with square pixels from a horizontal field of view.

    Returns:
        (3, 3) float64 intrinsic matrix with the principal point at the image centre.
    """
    fx = 0.5 * width / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[fx, 0.0, width / 2.0], [0.0, fx, height / 2.0], [0.0, 0.0, 1.0]])


def quat_xyzw_from_matrix(R: F64) -> F64:
    """Unit quaternion ``(x, y, z, w)`` of a 3x3 rotation matrix (w >= 0)."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def matrix_from_quat_xyzw(q: F64) -> F64:
    """3x3 rotation matrix of a quaternion ``(x, y, z, w)`` (normalised first)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def to_metric(sim3: F64, T: F64) -> F64:
    """Apply a Sim(3) ``[[sR, t], [0, 1]]`` (4, 4) to a rigid pose ``T`` (4, 4), keeping it rigid (rotation
    unscaled): e.g. an SfM camera pose into the splat's metric frame, or a splat pose into the world."""
    s = float(np.cbrt(np.linalg.det(sim3[:3, :3])))
    out = sim3 @ T
    out[:3, :3] /= s
    return out
