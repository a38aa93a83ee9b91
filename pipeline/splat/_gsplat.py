"""``gsplat`` backend: thin call into ``gsplat.rasterization`` (CUDA only).

gsplat is imported lazily and only when CUDA is available: on a CPU-only machine importing it may start a
multi-minute CUDA JIT build and then fail (see notes/3dgs.md section 2).
"""

from __future__ import annotations

import importlib
import importlib.util

import torch
from torch import Tensor


def gsplat_available() -> bool:
    """Whether the gsplat backend can run here (CUDA present and the package installed; nothing imported)."""
    return torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None


def rasterize_gsplat(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    sh_degree: int | None,
    near_plane: float,
    far_plane: float,
    backgrounds: Tensor | None,
    render_mode: str,
    eps2d: float,
    tile_size: int,
) -> tuple[Tensor, Tensor, dict]:
    """Render with gsplat's CUDA rasterizer (classic mode, non-packed meta).

    Args:
        means, quats, scales, opacities, colors, viewmats, Ks, width, height, sh_degree, near_plane,
            far_plane, backgrounds, render_mode, eps2d, tile_size: as :func:`pipeline.splat.rasterization`.

    Returns:
        ``(renders (C, H, W, X), alphas (C, H, W, 1), meta)``; meta gains ``n_isects`` and ``backend``.

    Raises:
        RuntimeError: if CUDA or gsplat is unavailable.
    """
    if not gsplat_available():
        raise RuntimeError("backend 'gsplat' needs CUDA and the gsplat package")
    gsplat = importlib.import_module("gsplat")
    renders, alphas, meta = gsplat.rasterization(
        means,
        quats,
        scales,
        opacities,
        colors,
        viewmats,
        Ks,
        width,
        height,
        near_plane=near_plane,
        far_plane=far_plane,
        eps2d=eps2d,
        sh_degree=sh_degree,
        packed=False,
        tile_size=tile_size,
        backgrounds=backgrounds,
        render_mode=render_mode,
        rasterize_mode="classic",
    )
    meta["n_isects"] = int(meta["flatten_ids"].numel())
    meta["backend"] = "gsplat"
    if meta["means2d"].requires_grad:
        meta["means2d"].retain_grad()
    return renders, alphas, meta
