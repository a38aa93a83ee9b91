"""Tracking drives: episodes as deployment sees them, states labelled by the noise-free expert."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.errors import ConfigError
from pipeline.sim.drives import densify
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.render import CameraConfig, Renderer
from pipeline.sim.robot import RobotConfig
from pipeline.sim.scenes import Scene
from pipeline.sim.tracks import TrackConfig, expert_labels, tracking_drives

CAM = CameraConfig(width=48, height=27)


def _straight(grid: OccupancyGrid) -> tuple[np.ndarray, np.ndarray]:
    """A free straight segment of the tiny room along +x (with room 0.25 m to its left), its dense path and
    targets 0.5 m apart."""
    rng = np.random.default_rng(3)
    for _ in range(500):
        x, y = grid.sample_free(rng, min_clearance=0.2)
        b = (x + 2.0, y)
        if grid.segment_free((x, y), b) and grid.is_free(*b) and grid.is_free(x + 0.3, y + 0.25):
            path = densify(np.array([[x, y], b]))
            targets = np.array([[x + 0.5 * k, y, 0.0] for k in range(1, 5)])
            return path, targets
    raise AssertionError("no 2 m straight free segment in tiny")


def test_expert_labels_point_along_the_path_and_count_steps(tiny_grid: OccupancyGrid) -> None:
    path, targets = _straight(tiny_grid)
    cfg = TrackConfig()
    start = (float(path[0, 0]), float(path[0, 1]), 0.0)
    wp, steps, passed = expert_labels(tiny_grid, RobotConfig(), path, targets, start, cfg)
    assert wp.shape == (8, 2) and steps.shape == (4,)
    assert np.all(np.diff(wp[:, 0]) > 0.05) and np.all(np.abs(wp[:, 1]) < 0.05), "expert drives straight"
    assert wp[-1, 0] == pytest.approx(8 * 0.125, abs=0.02), "full speed: 0.125 m per step"
    assert steps == pytest.approx([4, 8, 12, 16], abs=0.6), "0.5 m per target = 4 steps"
    assert not passed.any()
    # Behind the second target, facing along the path: the first is passed and costs the turn back.
    mid = (float(targets[1, 0]) + 0.2, float(targets[1, 1]), 0.0)
    _, steps2, passed2 = expert_labels(tiny_grid, RobotConfig(), path, targets, mid, cfg)
    assert passed2.tolist() == [True, True, False, False]
    assert steps2[0] >= cfg.passed_penalty_steps and steps2[2] < steps2[3] < 12


def test_expert_labels_steer_back_to_the_path(tiny_grid: OccupancyGrid) -> None:
    path, targets = _straight(tiny_grid)
    left = (float(path[0, 0]) + 0.3, float(path[0, 1]) + 0.25, 0.0)  # 0.25 m left of the path, same heading
    wp, _, _ = expert_labels(tiny_grid, RobotConfig(), path, targets, left, TrackConfig())
    assert wp[-1, 1] < -0.15, "the expert's waypoints lead back to the path (to the robot's right)"


def test_label_min_speed_labels_an_in_place_turn_as_an_arc(tiny_grid: OccupancyGrid) -> None:
    path, targets = _straight(tiny_grid)
    back = (float(path[0, 0]), float(path[0, 1]), math.pi)  # facing away from the path
    tight = TrackConfig(arc_room_m=50.0)  # nowhere roomy: the expert turns in place
    wp0, _, _ = expert_labels(tiny_grid, RobotConfig(), path, targets, back, tight)
    assert np.linalg.norm(wp0, axis=1).max() < 0.05, "a turn over the whole horizon: all waypoints zero"
    wp, _, _ = expert_labels(tiny_grid, RobotConfig(), path, targets, back,
                             TrackConfig(arc_room_m=50.0, label_min_speed=0.08))
    assert np.linalg.norm(wp, axis=1).max() > 0.15, "the label is an arc, not a stop"
    assert abs(wp[-1, 1]) > 0.1, "the arc says which way the robot turns"
    with pytest.raises(ConfigError, match="label_min_speed"):
        TrackConfig(label_min_speed=-0.1)


def test_tracking_drives_are_labelled_deterministic_and_noisy(tiny: Scene, tiny_grid: OccupancyGrid) -> None:
    r = Renderer(tiny, CAM)
    cfg = TrackConfig(num_frames=80, seed=4, max_geodesic=4.0)
    eps = tracking_drives(r, tiny_grid, RobotConfig(), cfg)
    assert sum(len(e.frames) for e in eps) == 80
    for e in eps:
        t, m = e.target_steps.shape
        assert e.frames.shape == (t, 27, 48, 3) and e.actions.shape == (t, 8, 2) and e.poses.shape == (t, 3)
        assert e.target_images.shape == (m, 27, 48, 3) and e.target_poses.shape == (m, 3) and m >= 2
        gaps = np.hypot(*np.diff(e.target_poses[:-1, :2], axis=0).T)
        assert np.all(gaps <= cfg.spacing + 1e-6), "targets are 0.5 m apart along the path"
        assert np.all(np.isfinite(e.target_steps)) and np.all(e.target_steps >= 0)
    again = tracking_drives(r, tiny_grid, RobotConfig(), cfg)
    assert all(np.array_equal(a.frames, b.frames) and np.array_equal(a.target_steps, b.target_steps)
               for a, b in zip(eps, again, strict=True))
    # The DART noise moves the robot off the expert's own next step: executed != labelled.
    e = eps[0]
    c, s = math.cos(e.poses[0, 2]), math.sin(e.poses[0, 2])
    executed = (e.poses[1:9, :2] - e.poses[0, :2]) @ np.array([[c, -s], [s, c]])
    n = min(len(executed), 8)
    assert not np.allclose(executed[:n], e.actions[0, :n], atol=1e-3)


def test_track_config_is_validated() -> None:
    with pytest.raises(ConfigError, match="min_geodesic"):
        TrackConfig(min_geodesic=5.0, max_geodesic=4.0)
    with pytest.raises(ConfigError, match="burst_steps"):
        TrackConfig(burst_steps=(4, 2))


def test_far_off_the_path_rejoin_labels_head_back_to_the_path_not_straight_to_the_goal(
        tiny_grid: OccupancyGrid) -> None:
    rng = np.random.default_rng(5)
    for _ in range(2000):
        x, y = tiny_grid.sample_free(rng, min_clearance=0.2)
        b = (x + 2.5, y)
        if (tiny_grid.segment_free((x, y), b) and tiny_grid.is_free(*b)
                and tiny_grid.segment_free((x + 0.2, y + 0.7), (x + 2.5, y + 0.7))):
            break
    else:
        raise AssertionError("no room for the case in tiny")
    path = densify(np.array([[x, y], b]))
    targets = np.array([[x + 0.5 * k, y, 0.0] for k in range(1, 6)])
    pose = (x + 0.2, y + 0.7, 0.0)  # 0.7 m left of the path (beyond replan_m), facing along it
    ends = {}
    for mode in ("goal", "rejoin"):
        wp, _, _ = expert_labels(tiny_grid, RobotConfig(), path, targets, pose, TrackConfig(off_path=mode))
        ends[mode] = pose[1] + wp[-1, 1] - y  # lateral offset from the path after 8 waypoints
    assert ends["rejoin"] < ends["goal"] - 0.1, ends  # back towards the target views, not cutting to the goal
    assert ends["rejoin"] < 0.35
    with pytest.raises(ConfigError, match="off_path"):
        TrackConfig(off_path="nearest")
