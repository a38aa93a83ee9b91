"""CPU ray-cast renderer (open3d ``RaycastingScene``): RGB + metric z-depth for a pinhole camera.

Shading is view-independent: texture albedo x (ambient + diffuse |n . L|) with a fixed directional light,
which keeps a surface's appearance consistent across views (good for SfM and 3DGS).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.geometry import camera_pose, intrinsics_from_fov
from pipeline.sim.errors import ConfigError
from pipeline.sim.scenes import Scene
from pipeline.sim.shading import box_downsample, make_rays, shade_hits

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera on the robot (paper: 1280x720, 120 deg hfov, 0.4 m high; default lower resolution).

    Attributes:
        width, height: image size (px).
        hfov_deg: horizontal field of view (deg).
        height_m: optical centre height above the floor (m).
        pitch_deg: downward tilt (deg, positive looks down).
        antialias: supersampling factor per axis (1 = off); depth then takes the nearest sub-sample.
    """

    width: int = 320
    height: int = 180
    hfov_deg: float = 120.0
    height_m: float = 0.4
    pitch_deg: float = 0.0
    antialias: int = 1

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise ConfigError(f"CameraConfig.width/height must be >= 1, got {self.width}x{self.height}")
        if not 1.0 <= self.hfov_deg <= 179.0:
            raise ConfigError(f"CameraConfig.hfov_deg must be in [1, 179], got {self.hfov_deg}")
        if self.antialias < 1 or self.antialias > 8:
            raise ConfigError(f"CameraConfig.antialias must be in 1..8, got {self.antialias}")

    @property
    def K(self) -> F64:
        """(3, 3) intrinsics (principal point at the image centre, pixel centres at +0.5)."""
        return intrinsics_from_fov(self.width, self.height, self.hfov_deg)


@dataclass(frozen=True)
class ShadingConfig:
    """Lighting: albedo x (ambient + diffuse |n . light_dir|)."""

    ambient: float = 0.55
    diffuse: float = 0.45
    light_dir: tuple[float, float, float] = (0.35, 0.55, 0.76)
    background: tuple[int, int, int] = (0, 0, 0)


@dataclass(frozen=True)
class RenderResult:
    """One rendered view.

    Attributes:
        rgb: (H, W, 3) uint8.
        depth: (H, W) float32 metric z-depth along the optical axis (m), inf where nothing is hit.
    """

    rgb: NDArray[np.uint8]
    depth: NDArray[np.float32]


class Renderer:
    """Renders a :class:`Scene` from camera poses.

    Args:
        scene: the scene (everything per-scene is precomputed here, once).
        camera: camera configuration.
        backend: ``"raycast"`` (open3d RaycastingScene, CPU). Filament is not provided.
        shading: lighting parameters.

    Raises:
        ConfigError: unknown backend.
    """

    def __init__(
        self,
        scene: Scene,
        camera: CameraConfig | None = None,
        backend: str = "raycast",
        shading: ShadingConfig | None = None,
    ) -> None:
        import open3d as o3d

        if backend != "raycast":
            raise ConfigError(
                f"Renderer backend must be 'raycast', got {backend!r} (Filament is not built in)"
            )
        self.scene = scene
        self.camera = camera or CameraConfig()
        self.shading = shading or ShadingConfig()
        self._o3d = o3d
        self._rs = scene.raycasting_scene()
        a = self.camera.antialias
        W, H = self.camera.width * a, self.camera.height * a
        Ka = self.K.copy()
        Ka[:2] *= a
        self._wh = (W, H)
        u, v = np.meshgrid(np.arange(W, dtype=np.float64) + 0.5, np.arange(H, dtype=np.float64) + 0.5)
        dirs = np.stack([(u - Ka[0, 2]) / Ka[0, 0], (v - Ka[1, 2]) / Ka[1, 1], np.ones_like(u)], axis=-1)
        self._dirs_cam = dirs.reshape(-1, 3).astype(np.float32)  # camera-frame z = 1: t_hit == z-depth
        self._rays = np.empty((W * H, 6), dtype=np.float32)
        self._rgb = np.empty((W * H, 3), dtype=np.uint8)
        # Per-triangle precomputation.
        V = scene.vertices.astype(np.float64)
        P = V[scene.triangles]
        n = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
        L = np.asarray(self.shading.light_dir, dtype=np.float64)
        L /= np.linalg.norm(L)
        self._tri_shade = (self.shading.ambient + self.shading.diffuse * np.abs(n @ L)).astype(np.float32)
        Ha, Wa = scene.atlas.shape[:2]
        px = np.empty(scene.tri_uv.shape, dtype=np.float32)
        px[..., 0] = scene.tri_uv[..., 0].astype(np.float64) * Wa - 0.5
        px[..., 1] = (1.0 - scene.tri_uv[..., 1].astype(np.float64)) * Ha - 0.5
        self._tri_px = px
        if scene.vertex_colors is not None:
            self._tri_vcol = scene.vertex_colors[scene.triangles].astype(np.float32)
        else:
            self._tri_vcol = np.full((len(scene.triangles), 3, 3), 160.0, dtype=np.float32)
        self._charts = np.ascontiguousarray(scene.charts.reshape(-1, 4), dtype=np.int32)
        if len(self._charts) == 0:
            self._charts = np.zeros((1, 4), dtype=np.int32) + np.array([0, 0, 1, 1], dtype=np.int32)
        self._atlas = np.ascontiguousarray(scene.atlas)
        self._bg = np.asarray(self.shading.background, dtype=np.float32)

    @property
    def K(self) -> F64:
        """(3, 3) intrinsics of the output image."""
        return self.camera.K

    def camera_pose(self, x: float, y: float, yaw: float) -> F64:
        """(4, 4) ``T_world_cam`` of the robot camera at planar pose (x, y, yaw)."""
        return camera_pose(x, y, yaw, self.camera.height_m, math.radians(self.camera.pitch_deg))

    def cast(self, T_world_cam: F64) -> dict[str, Any]:
        """Bare ray cast for a camera pose (no shading), as numpy arrays of the supersampled image.

        Returns:
            ``{"t_hit": (N,) float32, "primitive_ids": (N,) uint32, "primitive_uvs": (N, 2) float32}``.

        Raises:
            ValueError: ``T_world_cam`` is not a finite 4x4 matrix.
        """
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"T_world_cam must be a finite 4x4 matrix, got shape {T.shape}")
        rays = self._rays
        make_rays(self._dirs_cam, T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32), rays)
        ans = self._rs.cast_rays(self._o3d.core.Tensor.from_numpy(rays))
        return {
            "t_hit": ans["t_hit"].numpy(),
            "primitive_ids": ans["primitive_ids"].numpy(),
            "primitive_uvs": ans["primitive_uvs"].numpy(),
        }

    def _shade(self, hit: dict[str, Any], out: NDArray[np.uint8]) -> None:
        shade_hits(
            hit["primitive_ids"],
            hit["primitive_uvs"],
            self._tri_px,
            self.scene.tri_chart,
            self._charts,
            self._atlas,
            self._tri_vcol,
            self._tri_shade,
            bool(self.scene.wrap),
            self._bg,
            out,
        )

    def render_rays(self, rays: NDArray[np.float32]) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """Shade arbitrary rays (e.g. an orthographic top-down view).

        Args:
            rays: (N, 6) float32 origins and directions (world frame).

        Returns:
            (rgb (N, 3) uint8, t_hit (N,) float32 in units of the direction length, inf on a miss).
        """
        r = np.ascontiguousarray(rays, dtype=np.float32).reshape(-1, 6)
        ans = self._rs.cast_rays(self._o3d.core.Tensor.from_numpy(r))
        hit = {k: ans[k].numpy() for k in ("t_hit", "primitive_ids", "primitive_uvs")}
        out = np.empty((len(r), 3), dtype=np.uint8)
        self._shade(hit, out)
        return out, hit["t_hit"].copy()

    def render(self, T_world_cam: F64) -> RenderResult:
        """Render RGB and depth.

        Args:
            T_world_cam: (4, 4) camera-to-world transform (OpenCV camera axes).

        Returns:
            :class:`RenderResult` at the configured resolution.
        """
        hit = self.cast(T_world_cam)
        self._shade(hit, self._rgb)
        W, H = self._wh
        rgb = self._rgb.reshape(H, W, 3)
        depth = hit["t_hit"].reshape(H, W)
        a = self.camera.antialias
        if a > 1:
            h, w = self.camera.height, self.camera.width
            out_rgb = np.empty((h, w, 3), dtype=np.uint8)
            out_depth = np.empty((h, w), dtype=np.float32)
            box_downsample(rgb, np.ascontiguousarray(depth), a, out_rgb, out_depth)
            return RenderResult(out_rgb, out_depth)
        return RenderResult(rgb.copy(), np.ascontiguousarray(depth, dtype=np.float32).copy())

    def render_pose(self, x: float, y: float, yaw: float) -> RenderResult:
        """Render from the robot camera at planar pose (x, y, yaw)."""
        return self.render(self.camera_pose(x, y, yaw))
