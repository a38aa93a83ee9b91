"""3D Gaussian Splatting: differentiable rasterizer (CPU backends, gsplat on CUDA)."""

from __future__ import annotations

from pipeline.splat.rasterize import rasterization

__all__ = ["rasterization"]
