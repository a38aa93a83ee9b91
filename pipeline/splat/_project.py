"""EWA projection of 3D Gaussians, spherical-harmonics colours and tile rectangles (pure torch, autograd).

Shared by every CPU backend of :func:`pipeline.splat.rasterization`. The maths follows gsplat's
``_torch_impl._persp_proj`` / ``_fully_fused_projection`` (pinhole, OpenCV camera, 1.3 x tan(fov/2) clamp of
the Jacobian's evaluation point, ``eps2d`` screen-space dilation), with one deliberate change: the screen
extent of a Gaussian is *opacity aware* -- the exact bounding box of the ellipse where
``opacity * exp(-sigma) >= 1/255`` -- so tile binning never drops a pixel the compositor would keep, and faint
Gaussians touch fewer tiles (Speedy-Splat). Pixel ``(row i, column j)`` is sampled at ``(j + 0.5, i + 0.5)``
like gsplat.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

ALPHA_THRESHOLD = 1.0 / 255.0
"""Contributions with alpha below this are skipped (gsplat ``ALPHA_THRESHOLD``)."""
MAX_ALPHA = 0.99
"""Per-Gaussian alpha clamp (gsplat ``MAX_ALPHA``)."""
TRANSMITTANCE_THRESHOLD = 1e-4
"""A pixel stops once its transmittance would fall to this (gsplat ``TRANSMITTANCE_THRESHOLD``)."""

# Real spherical-harmonics constants (graphdeco-inria utils/sh_utils.py, gsplat _torch_impl).
_SH_C0 = 0.28209479177387814
_SH_C1 = 0.4886025119029199
_SH_C2 = (
    1.0925484305920792,
    -1.0925484305920792,
    0.31539156525252005,
    -1.0925484305920792,
    0.5462742152960396,
)
_SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


@dataclass(frozen=True)
class Projection:
    """Per-camera screen-space Gaussians.

    Attributes:
        means2d: (C, N, 2) pixel coordinates of the projected centres (autograd).
        conics: (C, N, 3) upper triangle ``(a, b, c)`` of the inverse dilated 2D covariance (autograd).
        depths: (C, N) camera-frame z (autograd).
        extents: (C, N, 2) float half-widths in pixels of the ``alpha >= 1/255`` box (no grad; 0 if culled).
        radii: (C, N, 2) int32 ``ceil(extents)``; 0 for culled Gaussians (gsplat's ``radii`` meaning).
        visible: (C, N) bool, in front of the camera, inside the image and above the alpha threshold.
        tile_rects: (C, N, 4) int64 ``(tx0, tx1, ty0, ty1)`` half-open tile ranges; empty when not visible.
    """

    means2d: Tensor
    conics: Tensor
    depths: Tensor
    extents: Tensor
    radii: Tensor
    visible: Tensor
    tile_rects: Tensor


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices of (not necessarily unit) quaternions.

    Args:
        quats: (N, 4) quaternions ``(w, x, y, z)``.

    Returns:
        (N, 3, 3) rotation matrices.
    """
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def covariance_3d(quats: Tensor, scales: Tensor) -> Tensor:
    """World covariances ``R S S^T R^T``.

    Args:
        quats: (N, 4) ``(w, x, y, z)``.
        scales: (N, 3) linear standard deviations along the Gaussian's axes.

    Returns:
        (N, 3, 3) symmetric covariances.
    """
    M = quat_to_rotmat(quats) * scales[:, None, :]
    # Elementwise (broadcast + sum) instead of batched 3x3 matmuls: much cheaper on CPU, also under autograd.
    return (M[:, :, None, :] * M[:, None, :, :]).sum(-1)


def eval_sh(degree: int, coeffs: Tensor, dirs: Tensor) -> Tensor:
    """Evaluate real spherical harmonics (3DGS basis and ordering) and map to RGB like gsplat.

    Args:
        degree: SH degree in 0..3.
        coeffs: (..., K, 3) coefficients with ``K >= (degree + 1) ** 2``.
        dirs: (..., 3) viewing directions (camera -> Gaussian), normalised here.

    Returns:
        (..., 3) colours ``max(SH(dirs) + 0.5, 0)``.

    Raises:
        ValueError: if ``degree`` is outside 0..3 or ``K`` is too small.
    """
    if not 0 <= degree <= 3:
        raise ValueError(f"sh_degree must be in 0..3, got {degree}")
    if coeffs.shape[-2] < (degree + 1) ** 2:
        raise ValueError(
            f"colors has {coeffs.shape[-2]} SH coefficients, sh_degree {degree} needs {(degree + 1) ** 2}"
        )
    res = _SH_C0 * coeffs[..., 0, :]
    if degree > 0:
        d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        x, y, z = d[..., 0:1], d[..., 1:2], d[..., 2:3]
        res = (
            res
            - _SH_C1 * y * coeffs[..., 1, :]
            + _SH_C1 * z * coeffs[..., 2, :]
            - _SH_C1 * x * coeffs[..., 3, :]
        )
        if degree > 1:
            xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
            res = (
                res
                + _SH_C2[0] * xy * coeffs[..., 4, :]
                + _SH_C2[1] * yz * coeffs[..., 5, :]
                + _SH_C2[2] * (2.0 * zz - xx - yy) * coeffs[..., 6, :]
                + _SH_C2[3] * xz * coeffs[..., 7, :]
                + _SH_C2[4] * (xx - yy) * coeffs[..., 8, :]
            )
            if degree > 2:
                res = (
                    res
                    + _SH_C3[0] * y * (3 * xx - yy) * coeffs[..., 9, :]
                    + _SH_C3[1] * xy * z * coeffs[..., 10, :]
                    + _SH_C3[2] * y * (4 * zz - xx - yy) * coeffs[..., 11, :]
                    + _SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * coeffs[..., 12, :]
                    + _SH_C3[4] * x * (4 * zz - xx - yy) * coeffs[..., 13, :]
                    + _SH_C3[5] * z * (xx - yy) * coeffs[..., 14, :]
                    + _SH_C3[6] * x * (xx - 3 * yy) * coeffs[..., 15, :]
                )
    return torch.clamp_min(res + 0.5, 0.0)


def sh_colors(degree: int, coeffs: Tensor, means: Tensor, viewmats: Tensor) -> Tensor:
    """View-dependent colours of every Gaussian for every camera.

    Args:
        degree: SH degree in 0..3.
        coeffs: (N, K, 3) SH coefficients.
        means: (N, 3) world centres.
        viewmats: (C, 4, 4) world -> camera.

    Returns:
        (C, N, 3) colours.
    """
    R = viewmats[:, :3, :3]
    t = viewmats[:, :3, 3]
    campos = -(R.transpose(-1, -2) @ t[..., None])[..., 0]  # (C, 3)
    dirs = means[None, :, :] - campos[:, None, :]  # (C, N, 3)
    return eval_sh(degree, coeffs[None].expand(viewmats.shape[0], -1, -1, -1), dirs)


def project_gaussians(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
    eps2d: float,
    tile_size: int,
) -> Projection:
    """EWA-project Gaussians into C pinhole cameras and cull them.

    Args:
        means: (N, 3) world centres.
        quats: (N, 4) ``(w, x, y, z)`` rotations (normalised here).
        scales: (N, 3) linear scales.
        opacities: (N,) opacities in [0, 1].
        viewmats: (C, 4, 4) world -> camera (OpenCV).
        Ks: (C, 3, 3) intrinsics.
        width: image width in pixels.
        height: image height in pixels.
        near_plane: Gaussians with depth <= this are culled.
        far_plane: Gaussians with depth >= this are culled.
        eps2d: isotropic screen-space dilation added to the 2D covariance (px^2).
        tile_size: tile edge in pixels.

    Returns:
        The :class:`Projection`; culled entries of the differentiable outputs hold finite placeholder values.
    """
    R = viewmats[:, :3, :3]  # (C, 3, 3)
    t = viewmats[:, :3, 3]  # (C, 3)
    # One matmul per camera, not one over the batch: a batched matmul's kernel (and its rounding) depends on the
    # batch shape and the CPU, and a camera must render the same alone or in a batch.
    p_cam = torch.stack([means @ R[c].T for c in range(R.shape[0])]) + t[:, None, :]  # (C, N, 3)
    z = p_cam[..., 2]
    valid = (z > near_plane) & (z < far_plane)
    z_safe = torch.where(valid, z, torch.ones_like(z))
    fx, fy = Ks[:, 0, 0][:, None], Ks[:, 1, 1][:, None]
    cx, cy = Ks[:, 0, 2][:, None], Ks[:, 1, 2][:, None]
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    tx = z_safe * torch.minimum(torch.maximum(p_cam[..., 0] / z_safe, -lim_x_neg), lim_x_pos)
    ty = z_safe * torch.minimum(torch.maximum(p_cam[..., 1] / z_safe, -lim_y_neg), lim_y_pos)
    # cov2d = J R cov3d R^T J^T = (J R M)(J R M)^T with M = rot * scale: rows u, v of J R M (C, N, 3).
    # Written elementwise: batched 3x3 matmuls are slow on CPU, especially under autograd.
    M = quat_to_rotmat(quats) * scales[:, None, :]  # (N, 3, 3)
    A = torch.stack([torch.matmul(R[c], M) for c in range(R.shape[0])])  # (C, N, 3, 3) = R M, per camera
    u = (fx / z_safe)[..., None] * A[..., 0, :] - (fx * tx / z_safe**2)[..., None] * A[..., 2, :]
    v = (fy / z_safe)[..., None] * A[..., 1, :] - (fy * ty / z_safe**2)[..., None] * A[..., 2, :]
    sa = (u * u).sum(-1) + eps2d
    sb = (u * v).sum(-1)
    sc = (v * v).sum(-1) + eps2d
    det = sa * sc - sb * sb
    valid = valid & (det > 0)
    det_safe = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([sc / det_safe, -sb / det_safe, sa / det_safe], dim=-1)
    means2d = torch.stack([fx * p_cam[..., 0] / z_safe + cx, fy * p_cam[..., 1] / z_safe + cy], dim=-1)

    with torch.no_grad():
        o = opacities.detach()[None, :].expand_as(z)
        level = torch.log(torch.clamp_min(o / ALPHA_THRESHOLD, 1.0))  # sigma bound ln(255 o), >= 0
        valid = valid & (o >= ALPHA_THRESHOLD)
        var = torch.stack([sa.detach(), sc.detach()], dim=-1).clamp_min(0.0)
        ext = torch.sqrt(2.0 * level[..., None] * var) * (1.0 + 1e-4) + 1e-4  # float-rounding margin
        m2 = means2d.detach()
        # Pixel centres j + 0.5 inside [m - e, m + e].
        lo = torch.ceil(m2 - ext - 0.5)
        hi = torch.floor(m2 + ext - 0.5)
        size = torch.tensor([width, height], dtype=m2.dtype, device=m2.device)
        lo = torch.clamp(lo, min=0.0)
        hi = torch.minimum(hi, size - 1)
        valid = valid & (lo <= hi).all(dim=-1) & torch.isfinite(m2).all(dim=-1)
        lo_i = torch.where(valid[..., None], lo, torch.zeros_like(lo)).long()
        hi_i = torch.where(valid[..., None], hi, -torch.ones_like(hi)).long()
        t0 = torch.div(lo_i, tile_size, rounding_mode="floor")
        t1 = torch.div(hi_i, tile_size, rounding_mode="floor") + 1
        t1 = torch.where(valid[..., None], t1, t0)
        tile_rects = torch.stack([t0[..., 0], t1[..., 0], t0[..., 1], t1[..., 1]], dim=-1)
        extents = torch.where(valid[..., None], ext, torch.zeros_like(ext))
        radii = torch.ceil(extents).to(torch.int32)
    return Projection(
        means2d=means2d,
        conics=conics,
        depths=z,
        extents=extents,
        radii=radii,
        visible=valid,
        tile_rects=tile_rects,
    )


def n_tiles(width: int, height: int, tile_size: int) -> tuple[int, int]:
    """Tile grid size ``(tiles_x, tiles_y)`` for an image."""
    return math.ceil(width / tile_size), math.ceil(height / tile_size)
