"""Public entry point of the 3DGS rasterizer, in the spirit of ``gsplat.rasterization``.

Backends:

* ``torch``: pure-torch tiled reference differentiated by autograd (the test oracle; slow, memory hungry);
* ``cpu``: numba tile kernels (parallel over tiles) with a hand-written backward;
* ``gsplat``: gsplat's CUDA rasterizer (imported only when CUDA is available);
* ``auto``: ``gsplat`` when available, else ``cpu``.

Projection (EWA, ``eps2d`` dilation) and SH evaluation are torch autograd code (:mod:`pipeline.splat._project`)
for ``torch``; ``cpu`` runs the same maths as numba kernels with a hand-written backward
(:mod:`pipeline.splat._project_kernels`), except when ``viewmats`` or ``Ks`` require grad (those kernels give
cameras no gradient, so the torch projection is used then). Background blending and expected depth are shared.
"""

from __future__ import annotations

import torch
from torch import Tensor

from pipeline.splat._cpu import bin_gaussians_cpu, composite_cpu, project_cpu
from pipeline.splat._gsplat import gsplat_available, rasterize_gsplat
from pipeline.splat._project import n_tiles, project_gaussians, sh_colors
from pipeline.splat._torch_ref import bin_gaussians_torch, composite_torch

RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")
BACKENDS = ("auto", "torch", "cpu", "gsplat")


class RasterizationInputError(ValueError):
    """Invalid argument to :func:`rasterization`; the message names the offending argument."""


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise RasterizationInputError(msg)


def _validate(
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
    backgrounds: Tensor | None,
    render_mode: str,
    tile_size: int,
    backend: str,
    near_plane: float,
    far_plane: float,
) -> None:
    _check(means.ndim == 2 and means.shape[1] == 3, f"means must be (N, 3), got {tuple(means.shape)}")
    N = means.shape[0]
    _check(quats.shape == (N, 4), f"quats must be (N, 4) = ({N}, 4), got {tuple(quats.shape)}")
    _check(scales.shape == (N, 3), f"scales must be (N, 3) = ({N}, 3), got {tuple(scales.shape)}")
    _check(opacities.shape == (N,), f"opacities must be (N,) = ({N},), got {tuple(opacities.shape)}")
    _check(
        viewmats.ndim == 3 and viewmats.shape[1:] == (4, 4),
        f"viewmats must be (C, 4, 4), got {tuple(viewmats.shape)}",
    )
    C = viewmats.shape[0]
    _check(C >= 1, "viewmats must hold at least one camera")
    _check(Ks.shape == (C, 3, 3), f"Ks must be (C, 3, 3) = ({C}, 3, 3), got {tuple(Ks.shape)}")
    _check(isinstance(width, int) and width > 0, f"width must be a positive int, got {width!r}")
    _check(isinstance(height, int) and height > 0, f"height must be a positive int, got {height!r}")
    _check(
        isinstance(tile_size, int) and tile_size > 0, f"tile_size must be a positive int, got {tile_size!r}"
    )
    _check(render_mode in RENDER_MODES, f"render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
    _check(backend in BACKENDS, f"backend must be one of {BACKENDS}, got {backend!r}")
    _check(0.0 <= near_plane < far_plane, f"need 0 <= near_plane < far_plane, got {near_plane}, {far_plane}")
    if sh_degree is None:
        _check(
            colors.shape in ((N, 3), (C, N, 3)),
            f"colors must be (N, 3) or (C, N, 3) RGB when sh_degree is None, got {tuple(colors.shape)}",
        )
    else:
        _check(0 <= sh_degree <= 3, f"sh_degree must be in 0..3, got {sh_degree}")
        _check(
            colors.ndim == 3
            and colors.shape[0] == N
            and colors.shape[2] == 3
            and colors.shape[1] >= (sh_degree + 1) ** 2,
            f"colors must be (N, K >= {(sh_degree + 1) ** 2}, 3) SH coefficients for sh_degree {sh_degree}, "
            f"got {tuple(colors.shape)}",
        )
    if backgrounds is not None:
        _check(
            backgrounds.shape == (C, 3),
            f"backgrounds must be (C, 3) = ({C}, 3), got {tuple(backgrounds.shape)}",
        )
    dtype = means.dtype
    _check(dtype in (torch.float32, torch.float64), f"means must be float32 or float64, got {dtype}")
    named = {"quats": quats, "scales": scales, "opacities": opacities, "colors": colors}
    for name, t in named.items():
        _check(t.dtype == dtype, f"{name} has dtype {t.dtype}, means has {dtype}")
    for name, t in {"means": means, **named, "viewmats": viewmats, "Ks": Ks}.items():
        # A finite sum proves every element finite (one cheap pass); only a non-finite sum (a NaN/inf element,
        # or an overflow of finite ones) needs the elementwise test.
        finite = bool(torch.isfinite(t.detach().sum())) or bool(torch.isfinite(t.detach()).all())
        _check(finite, f"{name} contains non-finite values")


def rasterization(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    sh_degree: int | None = None,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    backgrounds: Tensor | None = None,
    render_mode: str = "RGB",
    eps2d: float = 0.3,
    tile_size: int = 16,
    backend: str = "auto",
) -> tuple[Tensor, Tensor, dict]:
    """Render 3D Gaussians into C pinhole cameras (differentiable).

    Args:
        means: (N, 3) world centres.
        quats: (N, 4) rotations ``(w, x, y, z)``; need not be normalised.
        scales: (N, 3) linear (not log) scales.
        opacities: (N,) opacities in [0, 1] (post-sigmoid).
        colors: (N, K, 3) SH coefficients when ``sh_degree`` is set, else (N, 3) or (C, N, 3) RGB.
        viewmats: (C, 4, 4) world -> camera transforms (OpenCV axes).
        Ks: (C, 3, 3) intrinsics.
        width: image width W in pixels.
        height: image height H in pixels.
        sh_degree: SH degree 0..3 to evaluate, or None for plain colours.
        near_plane: Gaussians at depth <= near_plane are culled.
        far_plane: Gaussians at depth >= far_plane are culled.
        backgrounds: optional (C, 3) background colours blended with weight ``1 - alpha`` (RGB channels only).
        render_mode: "RGB", "D" (accumulated depth), "ED" (expected depth = D / alpha), "RGB+D" or "RGB+ED".
        eps2d: screen-space dilation added to every 2D covariance (px^2).
        tile_size: tile edge in pixels.
        backend: "auto", "torch", "cpu" or "gsplat" (see module docstring).

    Returns:
        ``(renders, alphas, meta)``: renders (C, H, W, 3 | 1 | 4), alphas (C, H, W, 1) and a meta dict with
        ``means2d`` (C, N, 2; ``retain_grad()`` already called when it requires grad, for densification),
        ``radii`` (C, N, 2) int32 (0 = culled), ``depths`` (C, N), ``conics`` (C, N, 3), ``opacities``
        (C, N), ``tiles_per_gauss`` (C, N), ``n_isects`` (int), ``isect_offsets`` (C, tiles_y, tiles_x),
        ``flatten_ids`` (I,), ``tile_width``, ``tile_height``, ``tile_size``, ``width``, ``height``,
        ``n_cameras`` and ``backend``.

    Raises:
        RasterizationInputError: on a bad shape, dtype, value or option (the message names it).
        RuntimeError: if ``backend="gsplat"`` without CUDA + gsplat.
    """
    _validate(
        means,
        quats,
        scales,
        opacities,
        colors,
        viewmats,
        Ks,
        width,
        height,
        sh_degree,
        backgrounds,
        render_mode,
        tile_size,
        backend,
        near_plane,
        far_plane,
    )
    if backend == "auto":
        backend = "gsplat" if means.is_cuda and gsplat_available() else "cpu"
    if backend == "gsplat":
        return rasterize_gsplat(
            means,
            quats,
            scales,
            opacities,
            colors,
            viewmats,
            Ks,
            width,
            height,
            sh_degree,
            near_plane,
            far_plane,
            backgrounds,
            render_mode,
            eps2d,
            tile_size,
        )
    for name, t in {"means": means, "viewmats": viewmats, "Ks": Ks}.items():
        _check(t.device.type == "cpu", f"backend {backend!r} needs CPU tensors; {name} is on {t.device}")

    dtype = means.dtype
    viewmats = viewmats.to(dtype)
    Ks = Ks.to(dtype)
    C, N = viewmats.shape[0], means.shape[0]
    tiles_x, tiles_y = n_tiles(width, height, tile_size)
    want_sh = render_mode.startswith("RGB") and sh_degree is not None
    sh_rgb: Tensor | None = None
    if backend == "cpu" and not (viewmats.requires_grad or Ks.requires_grad):
        # Fused numba projection + SH (no camera gradients); the torch path below stays the oracle.
        proj, sh_rgb = project_cpu(
            means,
            quats,
            scales,
            opacities,
            colors if want_sh else None,
            viewmats,
            Ks,
            sh_degree,
            width,
            height,
            near_plane,
            far_plane,
            eps2d,
            tile_size,
        )
    else:
        proj = project_gaussians(
            means, quats, scales, opacities, viewmats, Ks, width, height, near_plane, far_plane, eps2d, tile_size
        )
        if want_sh:
            assert sh_degree is not None
            sh_rgb = sh_colors(sh_degree, colors, means, viewmats)

    feats: list[Tensor] = []
    if render_mode.startswith("RGB"):
        if sh_rgb is not None:
            feats.append(sh_rgb)
        else:
            feats.append(colors.expand(C, N, 3) if colors.ndim == 2 else colors)
    if render_mode != "RGB":
        feats.append(proj.depths[..., None])
    feat = torch.cat(feats, dim=-1) if len(feats) > 1 else feats[0]  # (C, N, D)

    xy_flat = proj.means2d.reshape(C * N, 2)
    conic_flat = proj.conics.reshape(C * N, 3)
    feat_flat = feat.reshape(C * N, feat.shape[-1])
    if backend == "torch":
        offsets, flatten_ids = bin_gaussians_torch(proj, tiles_x, tiles_y)
        opac_flat = opacities[None].expand(C, N).reshape(C * N)
        render, alphas = composite_torch(
            xy_flat, conic_flat, opac_flat, feat_flat, offsets, flatten_ids, C, width, height, tile_size
        )
    else:
        offsets, flatten_ids = bin_gaussians_cpu(proj, tiles_x, tiles_y)
        # The kernels gather through flatten_ids themselves and sum the per-intersection gradients back in
        # intersection order on one thread (deterministic, like index_select's index_add_ backward).
        render, alphas = composite_cpu(
            xy_flat,
            conic_flat,
            opacities,
            feat_flat,
            proj.extents.reshape(C * N, 2),
            offsets,
            flatten_ids,
            C,
            width,
            height,
            tile_size,
        )

    outputs: list[Tensor] = []
    if render_mode.startswith("RGB"):
        rgb = render[..., :3]
        if backgrounds is not None:
            rgb = rgb + (1.0 - alphas) * backgrounds.to(dtype)[:, None, None, :]
        outputs.append(rgb)
    if render_mode != "RGB":
        depth = render[..., -1:]
        if render_mode.endswith("ED"):
            depth = depth / torch.clamp_min(alphas, 1e-10)
        outputs.append(depth)
    renders = torch.cat(outputs, dim=-1) if len(outputs) > 1 else outputs[0]

    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    tiles_per_gauss = (proj.tile_rects[..., 1] - proj.tile_rects[..., 0]) * (
        proj.tile_rects[..., 3] - proj.tile_rects[..., 2]
    )
    meta = {
        "means2d": means2d,
        "radii": proj.radii,
        "depths": proj.depths,
        "conics": proj.conics,
        "opacities": opacities[None].expand(C, N),
        "tiles_per_gauss": tiles_per_gauss,
        "n_isects": int(flatten_ids.numel()),
        "isect_offsets": offsets[:-1].reshape(C, tiles_y, tiles_x),
        "flatten_ids": flatten_ids,
        "tile_width": tiles_x,
        "tile_height": tiles_y,
        "tile_size": tile_size,
        "width": width,
        "height": height,
        "n_cameras": C,
        "backend": backend,
    }
    return renders, alphas, meta
