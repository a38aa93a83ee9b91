"""Exploration: exact frame count at 0.5 s, frames consistent with the renderer, no_explore respected."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from pipeline.sim.explore import ExploreConfig, explore
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.polygons import points_in_polygon
from pipeline.sim.render import CameraConfig, Renderer
from pipeline.sim.robot import RobotConfig
from pipeline.sim.scenes import Scene, build_scene
from tests.sim.conftest import TWO_ROOMS_NO_EXPLORE, write_toml

CAM = CameraConfig(width=96, height=54)


def test_exploring_tiny_yields_exactly_db_size_frames(tiny: Scene, tiny_grid: OccupancyGrid) -> None:
    renderer = Renderer(tiny, CAM)
    progress: list[tuple[int, int]] = []
    frames = list(
        explore(
            tiny,
            renderer,
            RobotConfig(),
            tiny_grid,
            ExploreConfig(db_size=45, seed=1),
            on_progress=lambda i, n: progress.append((i, n)),
        )
    )
    assert len(frames) == 45 and progress[-1] == (45, 45)
    assert [f.index for f in frames] == list(range(45))
    assert np.allclose(np.diff([f.t for f in frames]), 0.5) and frames[0].t == 0.0
    f = frames[-1]
    assert f.rgb.shape == (54, 96, 3) and f.depth.shape == (54, 96)
    again = renderer.render(f.T_world_cam)
    assert np.array_equal(again.rgb, f.rgb)
    assert np.allclose(f.T_world_cam, renderer.camera_pose(*f.pose_gt))
    for fr in frames:
        assert tiny_grid.is_free(fr.pose_gt[0], fr.pose_gt[1])
        assert 0.0 <= fr.cmd[0] <= 0.25 and abs(fr.cmd[1]) <= 0.5
    path = sum(math.dist(a.pose_gt[:2], b.pose_gt[:2]) for a, b in zip(frames, frames[1:], strict=False))
    assert path > 1.0  # it drove, not only turned
    assert frames[0].odom == (0.0, 0.0, 0.0)
    # Same config -> identical trajectory.
    frames2 = list(explore(tiny, renderer, RobotConfig(), tiny_grid, ExploreConfig(db_size=45, seed=1)))
    assert [f.pose_gt for f in frames2] == [f.pose_gt for f in frames]


def test_no_explore_room_is_seen_but_not_entered(tmp_path: Path) -> None:
    write_toml(tmp_path, "tworooms", TWO_ROOMS_NO_EXPLORE)
    scene = build_scene("tworooms", definitions_dir=tmp_path)
    grid = OccupancyGrid.from_scene(scene, 0.18)
    poly = np.asarray(scene.metadata()["no_explore"][0]["polygon"])
    renderer = Renderer(scene, CAM)
    cfg = ExploreConfig(db_size=110, seed=0, start=(1.0, 1.5, math.pi))
    frames = list(explore(scene, renderer, RobotConfig(), grid, cfg))
    poses = np.array([f.pose_gt[:2] for f in frames])
    assert not points_in_polygon(poses, poly).any()
    assert poses[:, 0].max() > 2.5  # it explored the main room towards the door
    seen_inside = 0
    K = renderer.K
    for f in frames:
        v, u = np.mgrid[0:54:3, 0:96:3]
        z = f.depth[v, u]
        ok = np.isfinite(z)
        pc = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * z, (v + 0.5 - K[1, 2]) / K[1, 1] * z, z], -1)[ok]
        pw = pc @ f.T_world_cam[:3, :3].T + f.T_world_cam[:3, 3]
        seen_inside += int(points_in_polygon(pw[:, :2], poly).sum())
    assert seen_inside > 100  # the closed room was observed through its doorway
    # Exactly the requested frames even after the reachable area is fully explored.
    assert len(frames) == 110 and any(f.mode == "revisit" for f in frames)
