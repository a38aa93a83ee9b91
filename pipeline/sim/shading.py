"""Per-pixel texture lookup and shading kernels (numba), separated from the renderer's plumbing."""

from __future__ import annotations

import math
import warnings

import numba as nb
import numpy as np
from numpy.typing import NDArray

# numba probes TBB when picking a threading layer and warns about the old system TBB; workqueue/omp are used.
warnings.filterwarnings("ignore", message=".*TBB threading layer.*")


@nb.njit(parallel=True, cache=True, fastmath=False)
def shade_hits(
    prim: NDArray[np.uint32],
    uvs: NDArray[np.float32],
    tri_px: NDArray[np.float32],
    tri_chart: NDArray[np.int32],
    charts: NDArray[np.int32],
    atlas: NDArray[np.uint8],
    tri_vcol: NDArray[np.float32],
    tri_shade: NDArray[np.float32],
    wrap: bool,
    bg: NDArray[np.float32],
    out: NDArray[np.uint8],
) -> None:  # pragma: no cover
    """Colour of each ray hit: bilinear texture (or vertex colour) x per-triangle shading.

    Args:
        prim: (N,) hit triangle ids (0xFFFFFFFF = miss).
        uvs: (N, 2) barycentric coordinates (u, v) of the hit (p = (1-u-v) v0 + u v1 + v v2).
        tri_px: (T, 3, 2) corner texture coordinates in atlas pixels (texel centres at integers).
        tri_chart: (T,) chart index (-1: untextured).
        charts: (C, 4) chart rectangles (x0, y0, w, h).
        atlas: (Ha, Wa, 3) uint8.
        tri_vcol: (T, 3, 3) corner colours in [0, 255] for untextured triangles.
        tri_shade: (T,) shading factor.
        wrap: wrap coordinates inside the chart instead of clamping.
        bg: (3,) background colour for misses.
        out: (N, 3) uint8 output.
    """
    n = prim.shape[0]
    for k in nb.prange(n):
        t = prim[k]
        if t == 0xFFFFFFFF:
            for c in range(3):
                out[k, c] = np.uint8(bg[c])
            continue
        u = uvs[k, 0]
        v = uvs[k, 1]
        w0 = 1.0 - u - v
        ch = tri_chart[t]
        s = tri_shade[t]
        if ch < 0:
            for c in range(3):
                val = (w0 * tri_vcol[t, 0, c] + u * tri_vcol[t, 1, c] + v * tri_vcol[t, 2, c]) * s
                out[k, c] = np.uint8(min(max(val + 0.5, 0.0), 255.0))
            continue
        x = w0 * tri_px[t, 0, 0] + u * tri_px[t, 1, 0] + v * tri_px[t, 2, 0]
        y = w0 * tri_px[t, 0, 1] + u * tri_px[t, 1, 1] + v * tri_px[t, 2, 1]
        cx0 = charts[ch, 0]
        cy0 = charts[ch, 1]
        cw = charts[ch, 2]
        chh = charts[ch, 3]
        lx = x - cx0
        ly = y - cy0
        if wrap:
            lx = lx % cw
            ly = ly % chh
            ix = int(math.floor(lx))
            iy = int(math.floor(ly))
            fx = lx - ix
            fy = ly - iy
            ix = ix % cw
            iy = iy % chh
            ix1 = (ix + 1) % cw
            iy1 = (iy + 1) % chh
        else:
            lx = min(max(lx, 0.0), cw - 1.0)
            ly = min(max(ly, 0.0), chh - 1.0)
            ix = int(math.floor(lx))
            iy = int(math.floor(ly))
            fx = lx - ix
            fy = ly - iy
            ix1 = min(ix + 1, cw - 1)
            iy1 = min(iy + 1, chh - 1)
        ax0 = cx0 + ix
        ax1 = cx0 + ix1
        ay0 = cy0 + iy
        ay1 = cy0 + iy1
        for c in range(3):
            top = atlas[ay0, ax0, c] * (1.0 - fx) + atlas[ay0, ax1, c] * fx
            bot = atlas[ay1, ax0, c] * (1.0 - fx) + atlas[ay1, ax1, c] * fx
            val = (top * (1.0 - fy) + bot * fy) * s
            out[k, c] = np.uint8(min(max(val + 0.5, 0.0), 255.0))


@nb.njit(parallel=True, cache=True)
def make_rays(
    dirs_cam: NDArray[np.float32], R: NDArray[np.float32], t: NDArray[np.float32], out: NDArray[np.float32]
) -> None:  # pragma: no cover
    """World rays of a posed camera: ``out[k] = (t, R @ dirs_cam[k])``.

    Args:
        dirs_cam: (N, 3) camera-frame ray directions.
        R: (3, 3) camera-to-world rotation.
        t: (3,) camera centre in the world.
        out: (N, 6) output rays.
    """
    for k in nb.prange(dirs_cam.shape[0]):
        x, y, z = dirs_cam[k, 0], dirs_cam[k, 1], dirs_cam[k, 2]
        out[k, 0] = t[0]
        out[k, 1] = t[1]
        out[k, 2] = t[2]
        out[k, 3] = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z
        out[k, 4] = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z
        out[k, 5] = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z


@nb.njit(parallel=True, cache=True)
def box_downsample(
    rgb: NDArray[np.uint8],
    depth: NDArray[np.float32],
    a: int,
    out_rgb: NDArray[np.uint8],
    out_depth: NDArray[np.float32],
) -> None:  # pragma: no cover
    """Supersampling resolve: RGB box mean (rounded half up), depth = nearest sub-sample.

    Args:
        rgb: (a H, a W, 3) uint8.
        depth: (a H, a W) float32.
        a: factor per axis.
        out_rgb: (H, W, 3) uint8 output.
        out_depth: (H, W) float32 output.
    """
    H, W = out_depth.shape
    n = a * a
    for i in nb.prange(H):
        for j in range(W):
            dmin = np.inf
            s0 = 0
            s1 = 0
            s2 = 0
            for di in range(a):
                for dj in range(a):
                    y = i * a + di
                    x = j * a + dj
                    s0 += rgb[y, x, 0]
                    s1 += rgb[y, x, 1]
                    s2 += rgb[y, x, 2]
                    d = depth[y, x]
                    if d < dmin:
                        dmin = d
            out_rgb[i, j, 0] = (s0 * 2 + n) // (2 * n)
            out_rgb[i, j, 1] = (s1 * 2 + n) // (2 * n)
            out_rgb[i, j, 2] = (s2 * 2 + n) // (2 * n)
            out_depth[i, j] = dmin
