"""``cpu`` backend: numba tile binning and compositing with a hand-written backward.

:class:`RasterizeCPU` wraps the kernels of :mod:`pipeline.splat._cpu_kernels` in a
``torch.autograd.Function`` over per-intersection inputs; the gather that builds those inputs is ordinary
torch indexing, so autograd scatters the per-intersection gradients back to Gaussians (and to
``means2d`` for densification). Without grad, :func:`composite_cpu` calls the forward kernel directly.
"""

from __future__ import annotations

import os
import warnings
from typing import Any

import numba
import numpy as np
import torch
from torch import Tensor

from pipeline.splat._cpu_kernels import bin_gaussians, kernel_constants, raster_bwd, raster_fwd
from pipeline.splat._project import Projection


def bin_gaussians_cpu(proj: Projection, tiles_x: int, tiles_y: int) -> tuple[Tensor, Tensor]:
    """Tile/Gaussian intersections sorted by (camera, tile, depth) (numba counting sort).

    Args:
        proj: projection of C cameras x N Gaussians.
        tiles_x: tiles per row.
        tiles_y: tiles per column.

    Returns:
        ``(isect_offsets (C * tiles_y * tiles_x + 1,), flatten_ids (I,))`` int64, like
        :func:`pipeline.splat._torch_ref.bin_gaussians_torch`.
    """
    C, N = proj.visible.shape
    vis = proj.visible.reshape(-1).numpy()
    depth = proj.depths.detach().reshape(-1).numpy()
    idx = np.flatnonzero(vis)
    order = idx[np.argsort(depth[idx], kind="stable")].astype(np.int64)
    rects = np.ascontiguousarray(proj.tile_rects.reshape(-1, 4).numpy())
    offsets, ids = bin_gaussians(order, rects, N, tiles_x, tiles_x * tiles_y, C)
    return torch.from_numpy(offsets), torch.from_numpy(ids)


_TILE_CHUNK = 1  # tiles per work item of the parallel kernels (numba's default 0 = static split)
_warned_omp = False


def _warn_omp_wait_policy() -> None:
    """Warn once when numba's and torch's OpenMP pools may spin against each other (2-4x slowdown)."""
    global _warned_omp
    if not _warned_omp and os.environ.get("OMP_WAIT_POLICY", "").upper() != "PASSIVE":
        _warned_omp = True
        warnings.warn(
            "pipeline.splat cpu backend: OMP_WAIT_POLICY is not PASSIVE; numba and torch OpenMP threads spin "
            "against each other (measured 2-4x slower). Set OMP_WAIT_POLICY=PASSIVE before importing torch.",
            RuntimeWarning,
            stacklevel=4,
        )


def _np(t: Tensor) -> np.ndarray:
    return t.detach().contiguous().numpy()


def _pixel_args(
    dtype: type[np.floating], width: int, height: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(consts, pcx, pcy)`` kernel arguments: constants and pixel centres in the compute dtype."""
    pcx = np.arange(width, dtype=dtype) + dtype(0.5)
    pcy = np.arange(height, dtype=dtype) + dtype(0.5)
    return kernel_constants(dtype), pcx, pcy


def _forward(
    xy: Tensor,
    conic: Tensor,
    opac: Tensor,
    feat: Tensor,
    ext: Tensor,
    offsets: Tensor,
    n_cams: int,
    width: int,
    height: int,
    tile_size: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    dtype = np.float64 if xy.dtype == torch.float64 else np.float32
    D = feat.shape[-1]
    out_f = np.empty((n_cams, height, width, D), dtype=dtype)
    out_t = np.empty((n_cams, height, width), dtype=dtype)
    out_last = np.empty((n_cams, height, width), dtype=np.int64)
    # Tiles differ a lot in cost (empty sky vs cluttered floor): hand them out dynamically.
    with numba.parallel_chunksize(_TILE_CHUNK):
        raster_fwd(
            _np(xy),
            _np(conic),
            _np(opac),
            _np(feat),
            _np(ext).astype(dtype, copy=False),
            _np(offsets),
            n_cams,
            width,
            height,
            tile_size,
            out_f,
            out_t,
            out_last,
            *_pixel_args(dtype, width, height),
        )
    return out_f, out_t, out_last


class RasterizeCPU(torch.autograd.Function):
    """Differentiable compositing of per-intersection Gaussians (numba forward and backward)."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        xy: Tensor,
        conic: Tensor,
        opac: Tensor,
        feat: Tensor,
        ext: Tensor,
        offsets: Tensor,
        n_cams: int,
        width: int,
        height: int,
        tile_size: int,
    ) -> tuple[Tensor, Tensor]:
        """Composite; see :func:`composite_cpu` for shapes."""
        out_f, out_t, out_last = _forward(
            xy, conic, opac, feat, ext, offsets, n_cams, width, height, tile_size
        )
        f = torch.from_numpy(out_f)
        t = torch.from_numpy(out_t)
        ctx.save_for_backward(xy, conic, opac, feat, ext, offsets, f, t, torch.from_numpy(out_last))
        ctx.dims = (n_cams, width, height, tile_size)
        return f, (1.0 - t)[..., None]

    @staticmethod
    def backward(ctx: Any, v_f: Tensor | None, v_a: Tensor | None) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        """Per-intersection gradients from the numba backward kernel."""
        xy, conic, opac, feat, ext, offsets, f, t, last = ctx.saved_tensors
        n_cams, width, height, tile_size = ctx.dims
        v_f = torch.zeros_like(f) if v_f is None else v_f
        v_a = torch.zeros_like(t) if v_a is None else v_a[..., 0]
        n = xy.shape[0]
        dtype = f.numpy().dtype
        g_xy = np.empty((n, 2), dtype=dtype)
        g_conic = np.empty((n, 3), dtype=dtype)
        g_opac = np.empty((n,), dtype=dtype)
        g_feat = np.empty((n, feat.shape[-1]), dtype=dtype)
        with numba.parallel_chunksize(_TILE_CHUNK):
            raster_bwd(
                _np(xy),
                _np(conic),
                _np(opac),
                _np(feat),
                _np(ext).astype(dtype, copy=False),
                _np(offsets),
                n_cams,
                width,
                height,
                tile_size,
                f.numpy(),
                t.numpy(),
                last.numpy(),
                _np(v_f).astype(dtype, copy=False),
                _np(v_a).astype(dtype, copy=False),
                g_xy,
                g_conic,
                g_opac,
                g_feat,
                *_pixel_args(dtype.type, width, height),
            )
        return (
            torch.from_numpy(g_xy),
            torch.from_numpy(g_conic),
            torch.from_numpy(g_opac),
            torch.from_numpy(g_feat),
            None,
            None,
            None,
            None,
            None,
            None,
        )


def composite_cpu(
    xy: Tensor,
    conic: Tensor,
    opac: Tensor,
    feat: Tensor,
    ext: Tensor,
    isect_offsets: Tensor,
    n_cams: int,
    width: int,
    height: int,
    tile_size: int,
) -> tuple[Tensor, Tensor]:
    """Front-to-back compositing of binned, gathered Gaussians.

    Args:
        xy: (I, 2) pixel centres per intersection (in tile-list order).
        conic: (I, 3) conics ``(a, b, c)``.
        opac: (I,) opacities.
        feat: (I, D) features.
        ext: (I, 2) alpha-box half-widths (no grad).
        isect_offsets: (C * tiles + 1,) int64 tile list starts.
        n_cams: C.
        width: W.
        height: H.
        tile_size: tile edge in pixels.

    Returns:
        ``(features (C, H, W, D), alphas (C, H, W, 1))``.
    """
    _warn_omp_wait_policy()
    needs_grad = torch.is_grad_enabled() and any(x.requires_grad for x in (xy, conic, opac, feat))
    if not needs_grad:
        out_f, out_t, _ = _forward(
            xy, conic, opac, feat, ext, isect_offsets, n_cams, width, height, tile_size
        )
        return torch.from_numpy(out_f), torch.from_numpy(1.0 - out_t)[..., None]
    f, a = RasterizeCPU.apply(xy, conic, opac, feat, ext, isect_offsets, n_cams, width, height, tile_size)
    return f, a
