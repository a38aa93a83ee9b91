"""Pure-torch tiled rasterizer with autograd: the test oracle for the fast backends.

Tiles are processed in chunks; within a chunk every pixel is evaluated against every Gaussian of its tile
(padded to the chunk's longest list), so there is no per-Gaussian bounding box and no hand-written gradient:
torch autograd differentiates the compositing directly. Semantics match gsplat's classic rasterizer:
skip ``sigma < 0`` and ``alpha < 1/255``, ``alpha = min(0.99, o exp(-sigma))``, stop (excluding the Gaussian)
once the transmittance would drop to ``<= 1e-4``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from pipeline.splat._project import ALPHA_THRESHOLD, MAX_ALPHA, TRANSMITTANCE_THRESHOLD, Projection

_CHUNK_ELEMS = 1 << 21  # pixels x Gaussians evaluated per chunk


def bin_gaussians_torch(proj: Projection, tiles_x: int, tiles_y: int) -> tuple[Tensor, Tensor]:
    """Tile/Gaussian intersections, sorted by (camera, tile, depth), vectorised in torch.

    Args:
        proj: projection of C cameras x N Gaussians.
        tiles_x: tiles per image row.
        tiles_y: tiles per image column.

    Returns:
        ``(isect_offsets, flatten_ids)``: (C * tiles_y * tiles_x + 1,) int64 start of each tile's list and
        (I,) int64 flat ``camera * N + gaussian`` index of every intersection. Depth ties keep index order.
    """
    C, N = proj.visible.shape
    n_t = tiles_x * tiles_y
    vis_idx = torch.nonzero(proj.visible.reshape(-1), as_tuple=False)[:, 0]
    depth = proj.depths.detach().reshape(-1)[vis_idx]
    order = vis_idx[torch.argsort(depth, stable=True)]
    rects = proj.tile_rects.reshape(-1, 4)[order]
    w = rects[:, 1] - rects[:, 0]
    cnt = w * (rects[:, 3] - rects[:, 2])
    n_isect = int(cnt.sum())
    gid = torch.repeat_interleave(order, cnt)
    first = torch.repeat_interleave(torch.cumsum(cnt, 0) - cnt, cnt)
    local = torch.arange(n_isect, dtype=torch.int64) - first
    wr = torch.repeat_interleave(w, cnt)
    rr = torch.repeat_interleave(rects, cnt, dim=0)
    tx = rr[:, 0] + local % wr
    ty = rr[:, 2] + torch.div(local, wr, rounding_mode="floor")
    tile = torch.div(gid, N, rounding_mode="floor") * n_t + ty * tiles_x + tx
    perm = torch.argsort(tile, stable=True)
    flatten_ids = gid[perm]
    offsets = torch.searchsorted(tile[perm], torch.arange(C * n_t + 1, dtype=torch.int64))
    return offsets, flatten_ids


def composite_torch(
    xy: Tensor,
    conic: Tensor,
    opac: Tensor,
    feat: Tensor,
    isect_offsets: Tensor,
    flatten_ids: Tensor,
    n_cams: int,
    width: int,
    height: int,
    tile_size: int,
) -> tuple[Tensor, Tensor]:
    """Front-to-back alpha compositing of binned Gaussians (autograd reference).

    Args:
        xy: (M, 2) pixel centres of the flat ``camera * N + gaussian`` entries.
        conic: (M, 3) inverse 2D covariances ``(a, b, c)``.
        opac: (M,) opacities.
        feat: (M, D) features to composite (colours and/or depth).
        isect_offsets: (C * tiles + 1,) int64 tile list starts.
        flatten_ids: (I,) int64 flat entries of the intersections.
        n_cams: number of cameras C.
        width: image width W.
        height: image height H.
        tile_size: tile edge in pixels.

    Returns:
        ``(features, alphas)``: (C, H, W, D) composited features and (C, H, W, 1) accumulated opacity.
    """
    tiles_x = -(-width // tile_size)
    tiles_y = -(-height // tile_size)
    n_tiles = n_cams * tiles_x * tiles_y
    D = feat.shape[-1]
    P = tile_size * tile_size
    dtype = xy.dtype
    counts = isect_offsets[1:] - isect_offsets[:-1]
    tile_order = torch.argsort(counts, stable=True)
    ar = torch.arange(tile_size, dtype=dtype)
    # Pixel centres relative to the tile's top-left corner, (P, 2) in row-major order.
    loc = torch.stack(torch.meshgrid(ar, ar, indexing="xy"), dim=-1).reshape(P, 2) + 0.5
    out_f: list[Tensor] = []
    out_t: list[Tensor] = []
    i = 0
    while i < n_tiles:
        kmax = int(counts[tile_order[i]])
        j = i + 1
        # Grow the chunk while the padded work stays under budget (counts ascend along tile_order).
        while j < n_tiles and (j + 1 - i) * P * max(int(counts[tile_order[j]]), 1) <= _CHUNK_ELEMS:
            j += 1
        tiles = tile_order[i:j]
        kmax = int(counts[tiles].max())
        nt = tiles.shape[0]
        if kmax == 0:
            # Adding 0 from the inputs keeps the outputs on the autograd graph when nothing is in view.
            z0 = xy[:0].sum() + conic[:0].sum() + opac[:0].sum() + feat[:0].sum()
            out_f.append(torch.zeros(nt, P, D, dtype=dtype) + z0)
            out_t.append(torch.ones(nt, P, dtype=dtype) + z0)
            i = j
            continue
        ks = torch.arange(kmax, dtype=torch.int64)
        mask = ks[None, :] < counts[tiles][:, None]  # (nt, K)
        idx = torch.clamp(isect_offsets[tiles][:, None] + ks[None, :], max=max(flatten_ids.shape[0] - 1, 0))
        gids = flatten_ids[idx]  # (nt, K)
        t_local = tiles % (tiles_x * tiles_y)
        origin = torch.stack([(t_local % tiles_x) * tile_size, (t_local // tiles_x) * tile_size], dim=-1).to(
            dtype
        )
        pix = origin[:, None, :] + loc[None]  # (nt, P, 2)
        g_xy = xy[gids]  # (nt, K, 2)
        g_con = conic[gids]
        dx = g_xy[:, None, :, 0] - pix[:, :, None, 0]  # (nt, P, K)
        dy = g_xy[:, None, :, 1] - pix[:, :, None, 1]
        a = g_con[:, None, :, 0]
        b = g_con[:, None, :, 1]
        c = g_con[:, None, :, 2]
        sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
        alpha = torch.clamp(opac[gids][:, None, :] * torch.exp(-sigma), max=MAX_ALPHA)
        ok = mask[:, None, :] & (sigma >= 0) & (alpha >= ALPHA_THRESHOLD)
        alpha = torch.where(ok, alpha, torch.zeros_like(alpha))
        with torch.no_grad():
            keep = torch.cumprod(1.0 - alpha, dim=-1) > TRANSMITTANCE_THRESHOLD
        alpha = alpha * keep
        trans = torch.cumprod(1.0 - alpha, dim=-1)  # inclusive
        t_excl = torch.cat([torch.ones_like(trans[..., :1]), trans[..., :-1]], dim=-1)
        w = alpha * t_excl
        out_f.append(torch.einsum("tpk,tkd->tpd", w, feat[gids]))
        out_t.append(trans[..., -1])
        i = j
    f_all = torch.cat(out_f, dim=0)
    t_all = torch.cat(out_t, dim=0)
    inv = torch.empty_like(tile_order)
    inv[tile_order] = torch.arange(n_tiles, dtype=torch.int64)
    f_all = f_all[inv].reshape(n_cams, tiles_y, tiles_x, tile_size, tile_size, D)
    t_all = t_all[inv].reshape(n_cams, tiles_y, tiles_x, tile_size, tile_size)
    f_img = f_all.permute(0, 1, 3, 2, 4, 5).reshape(n_cams, tiles_y * tile_size, tiles_x * tile_size, D)
    t_img = t_all.permute(0, 1, 3, 2, 4).reshape(n_cams, tiles_y * tile_size, tiles_x * tile_size)
    return f_img[:, :height, :width], (1.0 - t_img[:, :height, :width])[..., None]
