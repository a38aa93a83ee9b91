"""``cpu`` backend: numba tile binning and compositing with a hand-written backward.

:class:`RasterizeCPU` wraps the kernels of :mod:`pipeline.splat._cpu_kernels` in a
``torch.autograd.Function`` over per-(camera, Gaussian) inputs; the kernels gather through the intersections'
``flatten_ids`` and the backward sums the per-intersection gradients back into (camera, Gaussian) rows in
intersection order (:func:`pipeline.splat._cpu_kernels.scatter_isect_grads`), which autograd then carries to
``means2d`` (for densification) and on. Without grad, :func:`composite_cpu` calls the forward kernel directly.

:class:`ProjectCPU` does the same for the projection and SH colours (kernels of
:mod:`pipeline.splat._project_kernels`): one numba call per direction instead of a few hundred small torch ops.
"""

from __future__ import annotations

import os
import warnings
from typing import Any

import numba
import numpy as np
import torch
from torch import Tensor

from pipeline.splat._cpu_kernels import (
    bin_gaussians_by_camera,
    kernel_constants,
    raster_bwd,
    raster_fwd,
    scatter_isect_grads,
)
from pipeline.splat._project import Projection
from pipeline.splat._project_kernels import project_bwd, project_fwd, sh_constants


def bin_gaussians_cpu(proj: Projection, tiles_x: int, tiles_y: int) -> tuple[Tensor, Tensor]:
    """Tile/Gaussian intersections sorted by (camera, tile, depth) (numba counting sort, cameras in parallel).

    Args:
        proj: projection of C cameras x N Gaussians.
        tiles_x: tiles per row.
        tiles_y: tiles per column.

    Returns:
        ``(isect_offsets (C * tiles_y * tiles_x + 1,), flatten_ids (I,))`` int64, like
        :func:`pipeline.splat._torch_ref.bin_gaussians_torch`.
    """
    vis = np.ascontiguousarray(proj.visible.numpy())
    depth = np.ascontiguousarray(proj.depths.detach().numpy())
    rects = np.ascontiguousarray(proj.tile_rects.reshape(-1, 4).numpy())
    offsets, ids = bin_gaussians_by_camera(depth, vis, rects, tiles_x, tiles_x * tiles_y)
    return torch.from_numpy(offsets), torch.from_numpy(ids)


_TILE_CHUNK = 1  # tiles (or Gaussian blocks) per work item of the parallel kernels (numba's default 0 = static split)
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
    ids: Tensor,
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
            _np(ids),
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
    """Differentiable compositing of binned (camera, Gaussian) splats (numba forward and backward)."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        xy: Tensor,
        conic: Tensor,
        opac: Tensor,
        feat: Tensor,
        ext: Tensor,
        offsets: Tensor,
        ids: Tensor,
        n_cams: int,
        width: int,
        height: int,
        tile_size: int,
    ) -> tuple[Tensor, Tensor]:
        """Composite; see :func:`composite_cpu` for shapes."""
        out_f, out_t, out_last = _forward(
            xy, conic, opac, feat, ext, offsets, ids, n_cams, width, height, tile_size
        )
        f = torch.from_numpy(out_f)
        t = torch.from_numpy(out_t)
        ctx.save_for_backward(xy, conic, opac, feat, ext, offsets, ids, f, t, torch.from_numpy(out_last))
        ctx.dims = (n_cams, width, height, tile_size)
        return f, (1.0 - t)[..., None]

    @staticmethod
    def backward(ctx: Any, v_f: Tensor | None, v_a: Tensor | None) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        """Per-intersection gradients from the numba backward kernel."""
        xy, conic, opac, feat, ext, offsets, ids, f, t, last = ctx.saved_tensors
        n_cams, width, height, tile_size = ctx.dims
        v_f = torch.zeros_like(f) if v_f is None else v_f
        v_a = torch.zeros_like(t) if v_a is None else v_a[..., 0]
        n = ids.shape[0]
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
                _np(ids),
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
        out_xy = np.empty(tuple(xy.shape), dtype=dtype)
        out_conic = np.empty(tuple(conic.shape), dtype=dtype)
        out_opac = np.empty(tuple(opac.shape), dtype=dtype)
        out_feat = np.empty(tuple(feat.shape), dtype=dtype)
        scatter_isect_grads(
            _np(ids), opac.shape[0], g_xy, g_conic, g_opac, g_feat, out_xy, out_conic, out_opac, out_feat
        )
        return (
            torch.from_numpy(out_xy),
            torch.from_numpy(out_conic),
            torch.from_numpy(out_opac),
            torch.from_numpy(out_feat),
            *([None] * 7),
        )


def composite_cpu(
    xy: Tensor,
    conic: Tensor,
    opac: Tensor,
    feat: Tensor,
    ext: Tensor,
    isect_offsets: Tensor,
    flatten_ids: Tensor,
    n_cams: int,
    width: int,
    height: int,
    tile_size: int,
) -> tuple[Tensor, Tensor]:
    """Front-to-back compositing of binned Gaussians.

    Args:
        xy: (C * N, 2) pixel centres of every (camera, Gaussian).
        conic: (C * N, 3) conics ``(a, b, c)``.
        opac: (N,) opacities.
        feat: (C * N, D) features.
        ext: (C * N, 2) alpha-box half-widths (no grad).
        isect_offsets: (C * tiles + 1,) int64 tile list starts.
        flatten_ids: (I,) int64 flat ``camera * N + gaussian`` index of each intersection, in tile-list order.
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
            xy, conic, opac, feat, ext, isect_offsets, flatten_ids, n_cams, width, height, tile_size
        )
        return torch.from_numpy(out_f), torch.from_numpy(1.0 - out_t)[..., None]
    f, a = RasterizeCPU.apply(
        xy, conic, opac, feat, ext, isect_offsets, flatten_ids, n_cams, width, height, tile_size
    )
    return f, a


class ProjectCPU(torch.autograd.Function):
    """Differentiable EWA projection and SH colours (numba forward and backward).

    Outputs ``(means2d (C, N, 2), conics (C, N, 3), depths (C, N), colors (C, N, 3) or (C, N, 0) when
    ``sh_degree < 0``, extents (C, N, 2), radii (C, N, 2) int32, visible (C, N) bool, tile_rects (C, N, 4)
    int64)``; the last four are not differentiable. Gradients flow to means, quats, scales and SH coefficients
    (not to viewmats or Ks, nor to opacities, which only cull).
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        means: Tensor,
        quats: Tensor,
        scales: Tensor,
        coeffs: Tensor,
        opacities: Tensor,
        viewmats: Tensor,
        Ks: Tensor,
        sh_degree: int,
        width: int,
        height: int,
        near_plane: float,
        far_plane: float,
        eps2d: float,
        tile_size: int,
    ) -> tuple[Tensor, ...]:
        """Project; see :func:`project_cpu` for the arguments."""
        dtype = np.float64 if means.dtype == torch.float64 else np.float32
        C, N = viewmats.shape[0], means.shape[0]
        means2d = np.empty((C, N, 2), dtype=dtype)
        conics = np.empty((C, N, 3), dtype=dtype)
        depths = np.empty((C, N), dtype=dtype)
        extents = np.empty((C, N, 2), dtype=dtype)
        radii = np.empty((C, N, 2), dtype=np.int32)
        visible = np.empty((C, N), dtype=np.bool_)
        rects = np.empty((C, N, 4), dtype=np.int64)
        colors = np.empty((C, N, 3 if sh_degree >= 0 else 0), dtype=dtype)
        # Blocks of Gaussians handed out dynamically, like the tiles: on a shared machine a static split
        # waits for whichever thread was preempted.
        with numba.parallel_chunksize(_TILE_CHUNK):
            project_fwd(
                _np(means),
                _np(quats),
                _np(scales),
                _np(opacities),
                _np(viewmats),
                _np(Ks),
                _np(coeffs),
                sh_constants(dtype),
                sh_degree,
                width,
                height,
                near_plane,
                far_plane,
                eps2d,
                tile_size,
                means2d,
                conics,
                depths,
                extents,
                radii,
                visible,
                rects,
                colors,
            )
        ctx.save_for_backward(means, quats, scales, coeffs, viewmats, Ks)
        ctx.opts = (sh_degree, width, height, near_plane, far_plane, eps2d)
        outs = tuple(
            torch.from_numpy(a) for a in (means2d, conics, depths, colors, extents, radii, visible, rects)
        )
        ctx.mark_non_differentiable(*outs[4:])
        return outs

    @staticmethod
    def backward(  # type: ignore[override]
        ctx: Any,
        v_means2d: Tensor,
        v_conics: Tensor,
        v_depths: Tensor,
        v_colors: Tensor,
        *_: Tensor,
    ) -> tuple[Tensor | None, ...]:
        """Gradients for means, quats, scales and coeffs from the numba backward kernel."""
        means, quats, scales, coeffs, viewmats, Ks = ctx.saved_tensors
        sh_degree, width, height, near_plane, far_plane, eps2d = ctx.opts
        dtype: type[np.floating[Any]] = np.float64 if means.dtype == torch.float64 else np.float32
        g_means = np.empty(tuple(means.shape), dtype=dtype)
        g_quats = np.empty(tuple(quats.shape), dtype=dtype)
        g_scales = np.empty(tuple(scales.shape), dtype=dtype)
        g_coeffs = np.empty(tuple(coeffs.shape) if sh_degree >= 0 else (0, 0, 3), dtype=dtype)
        # Blocks of Gaussians handed out dynamically, like the tiles: on a shared machine a static split
        # waits for whichever thread was preempted.
        with numba.parallel_chunksize(_TILE_CHUNK):
            project_bwd(
                _np(means),
                _np(quats),
                _np(scales),
                _np(viewmats),
                _np(Ks),
                _np(coeffs),
                sh_constants(dtype),
                sh_degree,
                width,
                height,
                near_plane,
                far_plane,
                eps2d,
                _np(v_means2d).astype(dtype, copy=False),
                _np(v_conics).astype(dtype, copy=False),
                _np(v_depths).astype(dtype, copy=False),
                _np(v_colors).astype(dtype, copy=False),
                g_means,
                g_quats,
                g_scales,
                g_coeffs,
            )
        return (
            torch.from_numpy(g_means),
            torch.from_numpy(g_quats),
            torch.from_numpy(g_scales),
            torch.from_numpy(g_coeffs) if sh_degree >= 0 else None,
            *([None] * 10),
        )


def project_cpu(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    coeffs: Tensor | None,
    viewmats: Tensor,
    Ks: Tensor,
    sh_degree: int | None,
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
    eps2d: float,
    tile_size: int,
) -> tuple[Projection, Tensor | None]:
    """Numba counterpart of ``project_gaussians`` + ``sh_colors`` (same values, hand-written backward).

    Args:
        means: (N, 3) world centres.
        quats: (N, 4) ``(w, x, y, z)``.
        scales: (N, 3) linear scales.
        opacities: (N,) opacities (culling only, no gradient).
        coeffs: (N, K, 3) SH coefficients, or None to skip colours.
        viewmats: (C, 4, 4) world -> camera (no gradient; see :func:`pipeline.splat.rasterization`).
        Ks: (C, 3, 3) intrinsics (no gradient).
        sh_degree: SH degree 0..3 (used when ``coeffs`` is given).
        width: W.
        height: H.
        near_plane: depths <= this are culled.
        far_plane: depths >= this are culled.
        eps2d: screen-space dilation (px^2).
        tile_size: tile edge in pixels.

    Returns:
        ``(projection, colors)``: the :class:`Projection` and (C, N, 3) SH colours (None without ``coeffs``).
    """
    deg = -1 if coeffs is None or sh_degree is None else sh_degree
    sh = coeffs if deg >= 0 else means.new_zeros((0, 0, 3))
    means2d, conics, depths, colors, extents, radii, visible, rects = ProjectCPU.apply(
        means,
        quats,
        scales,
        sh,
        opacities,
        viewmats,
        Ks,
        deg,
        width,
        height,
        float(near_plane),
        float(far_plane),
        float(eps2d),
        tile_size,
    )
    proj = Projection(
        means2d=means2d,
        conics=conics,
        depths=depths,
        extents=extents,
        radii=radii,
        visible=visible,
        tile_rects=rects,
    )
    return proj, (colors if deg >= 0 else None)
