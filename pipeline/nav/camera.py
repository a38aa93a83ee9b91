"""Planar robot pose (x, y, yaw) -> camera pose with the DB's fixed height, roll and pitch (GSplatVNM sec.
III-B).

The image DB is assumed to be captured with a fixed camera height and attitude.
:meth:`CameraRig.from_training_cameras`
removes each training camera's yaw (the heading of its optical axis, as
:func:`pipeline.geometry.matrix_to_pose2d`),
averages the remaining "tilt" rotations (chordal L2 mean: SVD projection of the mean matrix) and the heights,
and
:meth:`CameraRig.T_world_cam` re-applies a yaw: ``R = Rz(yaw) R_tilt``, ``t = (x, y, height)``. With pitch 0,
:meth:`CameraRig.level` reproduces :func:`pipeline.geometry.camera_pose`; its ``pitch`` is positive
*downwards* (the
optical axis' world z is ``-sin(pitch)``), as :attr:`CameraRig.pitch` reports.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.geometry import R_ROBOT_CAM
from pipeline.nav.errors import NavInputError

F64 = NDArray[np.float64]


def _rotz_batch(yaw: F64) -> F64:
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((yaw.shape[0], 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


@dataclass(frozen=True)
class CameraRig:
    """Fixed camera height and attitude of the robot.

    Attributes:
        height: optical-centre z of the camera (world units).
        R_tilt: (3, 3) camera-to-world rotation of a robot with yaw 0 (OpenCV camera axes).
    """

    height: float
    R_tilt: F64

    @classmethod
    def level(cls, height: float, pitch: float = 0.0) -> CameraRig:
        """A forward camera at ``height`` whose optical axis points ``pitch`` rad below the horizon."""
        c, s = math.cos(-pitch), math.sin(-pitch)
        R_pitch = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
        return cls(float(height), R_ROBOT_CAM @ R_pitch)

    @classmethod
    def from_training_cameras(cls, T_world_cams: F64) -> CameraRig:
        """Mean height and attitude of the training (DB) cameras.

        Args:
            T_world_cams: (N, 4, 4) camera-to-world poses (world z up, OpenCV camera axes), N >= 1.

        Returns:
            The rig.

        Raises:
            NavInputError: on a bad shape or non-finite poses.
        """
        T = np.asarray(T_world_cams, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] < 1 or not np.all(np.isfinite(T)):
            raise NavInputError(f"T_world_cams: expected finite (N, 4, 4) with N >= 1, got {T.shape}")
        R = T[:, :3, :3]
        yaw = np.arctan2(R[:, 1, 2], R[:, 0, 2])
        tilt = np.einsum("nji,njk->nik", _rotz_batch(yaw), R)  # Rz(-yaw) R
        U, _, Vt = np.linalg.svd(tilt.mean(axis=0))
        D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
        return cls(float(T[:, 2, 3].mean()), U @ D @ Vt)

    @property
    def pitch(self) -> float:
        """Downward tilt of the optical axis (rad, positive looks down)."""
        return float(math.asin(max(-1.0, min(1.0, -self.R_tilt[2, 2]))))

    @property
    def roll(self) -> float:
        """Rotation about the optical axis (rad, positive raises the image's right side (camera +x) in world
        z)."""
        return float(math.atan2(self.R_tilt[2, 0], -self.R_tilt[2, 1]))

    def T_world_cam(self, poses: F64) -> F64:
        """Camera-to-world transforms of planar poses.

        Args:
            poses: (B, 3) ``(x, y, yaw)``.

        Returns:
            (B, 4, 4) ``T_world_cam``.
        """
        q = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        T = np.zeros((q.shape[0], 4, 4))
        T[:, :3, :3] = _rotz_batch(q[:, 2]) @ self.R_tilt
        T[:, 0, 3], T[:, 1, 3], T[:, 2, 3], T[:, 3, 3] = q[:, 0], q[:, 1], self.height, 1.0
        return T

    def viewmats(self, poses: F64) -> F64:
        """World-to-camera matrices (B, 4, 4) of planar poses (B, 3) (the rasterizer's ``viewmats``)."""
        T = self.T_world_cam(poses)
        V = np.zeros_like(T)
        Rt = np.transpose(T[:, :3, :3], (0, 2, 1))
        V[:, :3, :3] = Rt
        V[:, :3, 3] = -np.einsum("nij,nj->ni", Rt, T[:, :3, 3])
        V[:, 3, 3] = 1.0
        return V

    def pose_render_fn(
        self, render_views: Callable[[F64], NDArray[np.generic]]
    ) -> Callable[[F64], NDArray[np.generic]]:
        """Wrap ``render_views(viewmats (B, 4, 4)) -> images (B, H, W, 3)`` into ``render(poses (B, 3))``."""

        def render(poses: F64) -> NDArray[np.generic]:
            return render_views(self.viewmats(poses))

        return render
