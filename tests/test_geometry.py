"""pipeline.geometry: look_at against the robot camera pose it must agree with."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.geometry import camera_pose, look_at, waypoint_reach


def test_look_at_is_the_robot_camera_pose_for_a_level_or_pitched_view() -> None:
    x, y, yaw, h = 1.0, -2.0, 0.7, 0.4
    ahead = np.array([x + math.cos(yaw), y + math.sin(yaw), h])
    np.testing.assert_allclose(look_at([x, y, h], ahead), camera_pose(x, y, yaw, h), atol=1e-12)
    pitch = 0.3  # looking down at a point 1 m ahead and tan(pitch) m below the camera
    below = ahead - [0.0, 0.0, math.tan(pitch)]
    np.testing.assert_allclose(look_at((x, y, h), below), camera_pose(x, y, yaw, h, pitch), atol=1e-12)


def test_look_at_axes_are_orthonormal_with_up_upwards_in_the_image() -> None:
    T = look_at([6.0, 0.0, 1.0], [0.0, 0.0, 0.0])
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) > 0 and T[2, 1] < 0, "image down points down in the world"
    np.testing.assert_array_equal(T[:3, 3], [6.0, 0.0, 1.0])
    np.testing.assert_allclose(T[:3, 2], -np.array([6.0, 0.0, 1.0]) / math.sqrt(37.0))
    side = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], up=(0.0, 1.0, 0.0))  # up need not be world z
    np.testing.assert_allclose(side[:3, 1], [0.0, -1.0, 0.0], atol=1e-12)


def test_waypoint_reach_is_the_farthest_waypoint_over_batches() -> None:
    turn = np.zeros((8, 2))  # an in-place turn or a stop: every waypoint at the robot
    arc = np.array([[0.04 * k, 0.01 * k * k] for k in range(1, 9)])
    assert float(waypoint_reach(turn)) == 0.0
    assert float(waypoint_reach(arc)) == pytest.approx(np.hypot(0.32, 0.64))
    both = waypoint_reach(np.stack([turn, arc, -arc]))
    assert both.shape == (3,) and both[0] == 0.0 and both[1] == both[2] == pytest.approx(np.hypot(0.32, 0.64))
