"""Renderer: determinism, metric z-depth, intrinsics, anti-aliasing."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import pytest

from pipeline.geometry import camera_pose
from pipeline.sim.errors import ConfigError
from pipeline.sim.render import CameraConfig, Renderer
from pipeline.sim.scenes import Scene


def test_render_is_deterministic(tiny: Scene) -> None:
    cam = CameraConfig(width=80, height=45)
    a = Renderer(tiny, cam).render_pose(1.2, 0.9, 0.7)
    b = Renderer(tiny, cam).render_pose(1.2, 0.9, 0.7)
    c = Renderer(tiny, cam).render_pose(1.2, 0.9, 0.8)
    assert a.rgb.shape == (45, 80, 3) and a.rgb.dtype == np.uint8
    assert a.depth.shape == (45, 80) and a.depth.dtype == np.float32
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth)
    assert not np.array_equal(a.rgb, c.rgb)
    assert a.rgb.std() > 20  # textured, not flat


def test_depth_is_hit_distance_along_optical_axis(tiny: Scene) -> None:
    cam = CameraConfig(width=64, height=36)
    r = Renderer(tiny, cam)
    T = camera_pose(1.5, 1.2, 0.4, 0.4)
    out = r.render(T)
    # Independent ray cast with unit-length directions: z-depth = t_unit * cos(angle to the optical axis).
    K = cam.K
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(36) + 0.5)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    d_unit = d_cam / np.linalg.norm(d_cam, axis=1, keepdims=True)
    d_world = d_unit @ T[:3, :3].T
    rays = np.concatenate([np.tile(T[:3, 3], (len(d_world), 1)), d_world], 1).astype(np.float32)
    t_unit = tiny.raycasting_scene().cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    expected = (t_unit * d_unit[:, 2]).reshape(36, 64)
    assert np.isfinite(out.depth).all()  # closed room: every ray hits
    np.testing.assert_allclose(out.depth, expected, rtol=1e-4, atol=1e-4)
    # Back-projected depth lies on the mesh (checks K, pixel centres and the pose together).
    pts_cam = d_cam * out.depth.reshape(-1, 1)
    pts_w = pts_cam @ T[:3, :3].T + T[:3, 3]
    dist = tiny.raycasting_scene().compute_distance(o3d.core.Tensor(pts_w.astype(np.float32))).numpy()
    assert dist.max() < 2e-3


def test_depth_of_a_fronto_parallel_wall_is_constant() -> None:
    # A single quad 2.5 m in front of the camera, perpendicular to the optical axis.
    V = np.array([[2.5, -10, -10], [2.5, 10, -10], [2.5, 10, 10], [2.5, -10, 10]], np.float32)
    T = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    scene = Scene(
        "quad",
        V,
        T,
        np.zeros((2, 3, 2), np.float32),
        np.full(2, -1, np.int32),
        np.zeros((0, 4), np.int32),
        np.zeros((1, 1, 3), np.uint8),
    )
    out = Renderer(scene, CameraConfig(width=40, height=20, hfov_deg=120.0)).render(camera_pose(0, 0, 0, 0.0))
    np.testing.assert_allclose(out.depth, 2.5, rtol=1e-6)
    out2 = Renderer(scene, CameraConfig(width=40, height=20)).render(camera_pose(0, 0, math.pi, 0.0))
    assert np.isinf(out2.depth).all() and (out2.rgb == 0).all()  # looking away: background, inf depth


def test_intrinsics_and_pose_helpers(tiny: Scene) -> None:
    r = Renderer(tiny)
    K = r.K
    assert K[0, 0] == pytest.approx(160 / math.tan(math.radians(60)))
    assert (K[0, 2], K[1, 2]) == (160.0, 90.0)
    T = r.camera_pose(1.0, 2.0, 0.5)
    assert T[2, 3] == pytest.approx(0.4)
    assert np.allclose(T[:3, 2], [math.cos(0.5), math.sin(0.5), 0.0])  # optical axis = robot heading


def test_antialias_equals_box_filtered_supersampled_render(tiny: Scene) -> None:
    T = camera_pose(2.0, 2.0, -1.0, 0.4)
    aa = Renderer(tiny, CameraConfig(width=40, height=24, antialias=2)).render(T)
    hi = Renderer(tiny, CameraConfig(width=80, height=48)).render(T)
    box = hi.rgb.reshape(24, 2, 40, 2, 3).astype(np.float32).mean(axis=(1, 3))
    assert np.array_equal(aa.rgb, (box + 0.5).astype(np.uint8))
    assert np.array_equal(aa.depth, hi.depth.reshape(24, 2, 40, 2).min(axis=(1, 3)))


def test_bad_config_and_pose_raise(tiny: Scene) -> None:
    with pytest.raises(ConfigError, match="antialias"):
        CameraConfig(antialias=0)
    with pytest.raises(ConfigError, match="hfov_deg"):
        CameraConfig(hfov_deg=200.0)
    with pytest.raises(ConfigError, match="backend"):
        Renderer(tiny, backend="filament")
    with pytest.raises(ValueError, match="4x4"):
        Renderer(tiny, CameraConfig(width=8, height=8)).render(np.eye(3))
