"""Goal drives (VNM training data where the goal, not momentum, decides the motion)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.errors import ConfigError
from pipeline.sim.drives import DriveConfig, goal_drives
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.render import CameraConfig, Renderer
from pipeline.sim.robot import RobotConfig
from pipeline.sim.scenes import Scene


def _drives(scene: Scene, grid: OccupancyGrid, cfg: DriveConfig) -> list:  # type: ignore[type-arg]
    renderer = Renderer(scene, CameraConfig(width=32, height=18))
    return list(goal_drives(scene, renderer, RobotConfig(), grid, cfg))


def test_drives_wait_then_drive_to_their_goal(tiny: Scene, tiny_grid: OccupancyGrid) -> None:
    cfg = DriveConfig(num_frames=240, seed=3, min_goal_m=1.0, max_goal_m=3.0)
    frames = _drives(tiny, tiny_grid, cfg)
    assert len(frames) == 240 and [f.index for f in frames] == list(range(240))
    segs = sorted({f.segment for f in frames})
    assert segs == list(range(len(segs))) and len(segs) >= 3
    yaws = []
    for s in segs[:-1]:  # the last drive may be cut by num_frames
        fs = [f for f in frames if f.segment == s]
        assert [f.mode for f in fs[: cfg.wait_frames]] == ["wait"] * cfg.wait_frames
        assert all(f.pose_gt == fs[0].pose_gt for f in fs[: cfg.wait_frames]), "moved while waiting"
        assert fs[-1].mode == "dwell", f"drive {s} ended without arriving"
        start, end = np.array(fs[0].pose_gt[:2]), np.array(fs[-1].pose_gt[:2])
        assert 0.5 < float(np.linalg.norm(end - start)) <= cfg.max_goal_m
        assert all(tiny_grid.is_free(*f.pose_gt[:2]) for f in fs)
        yaws.append(fs[0].pose_gt[2])
    # Random start headings: the first turn is decided by where the goal is.
    assert max(yaws) - min(yaws) > math.pi / 2


def test_drives_are_deterministic_and_validated(tiny: Scene, tiny_grid: OccupancyGrid) -> None:
    cfg = DriveConfig(num_frames=30, seed=1, min_goal_m=1.0, max_goal_m=3.0)
    a, b = _drives(tiny, tiny_grid, cfg), _drives(tiny, tiny_grid, cfg)
    assert [f.pose_gt for f in a] == [f.pose_gt for f in b]
    assert all(np.array_equal(x.rgb, y.rgb) for x, y in zip(a, b, strict=True))
    with pytest.raises(ConfigError, match="min_goal_m"):
        DriveConfig(min_goal_m=3.0, max_goal_m=2.0)
    with pytest.raises(ConfigError, match="no goal drive"):
        _drives(tiny, tiny_grid, DriveConfig(num_frames=5, min_goal_m=40.0, max_goal_m=50.0))
