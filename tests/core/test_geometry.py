"""Shared frame conventions (pipeline/geometry.py)."""

from __future__ import annotations

import math

import numpy as np

from pipeline.geometry import camera_pose, matrix_from_quat_xyzw, matrix_to_pose2d, quat_xyzw_from_matrix


def test_camera_looks_along_yaw_and_down_for_positive_pitch() -> None:
    T = camera_pose(1.0, 2.0, math.pi / 2, 0.4)
    assert np.allclose(T[:3, 2], [0.0, 1.0, 0.0], atol=1e-12)  # optical axis along +y for yaw 90 deg
    assert np.allclose(T[:3, 1], [0.0, 0.0, -1.0], atol=1e-12)  # image down = world down
    assert np.allclose(T[:3, 3], [1.0, 2.0, 0.4])
    tilted = camera_pose(0.0, 0.0, 0.0, 0.5, pitch=0.2)
    assert tilted[2, 2] < 0 and math.isclose(tilted[2, 2], -math.sin(0.2), rel_tol=1e-12)


def test_pose2d_and_quaternion_round_trips() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, y, yaw = rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-math.pi, math.pi)
        T = camera_pose(x, y, yaw, 0.4, pitch=rng.uniform(-0.3, 0.3))
        x2, y2, yaw2 = matrix_to_pose2d(T)
        assert math.isclose(x, x2) and math.isclose(y, y2) and abs(math.remainder(yaw - yaw2, 2 * math.pi)) < 1e-9
        q = quat_xyzw_from_matrix(T[:3, :3])
        assert q[3] >= 0 and np.allclose(matrix_from_quat_xyzw(q), T[:3, :3], atol=1e-12)
