"""Numba kernels of the ``cpu`` rasterizer: binning, forward compositing and its hand-written backward.

Each raster kernel runs one tile per ``prange`` iteration and loops Gaussians (front to back) outside pixels,
visiting only the rows of the Gaussian's ``alpha >= 1/255`` box inside the tile. Per-pixel state (T, and
in the backward the running sum of composited features) lives in tile-local arrays, so the backward replays
the forward in the same order -- no division to undo transmittance, no atomics: every intersection belongs to
exactly one tile and gets its own gradient row.

The forward evaluates whole tile rows of the box branch-free (pixels outside the box, below the alpha
threshold or already saturated get alpha 0, which leaves T and the features exactly as they were), so LLVM
vectorises it; ``exp`` is :func:`_exp_neg`, a polynomial that vectorises where libm's does not. The backward
keeps libm's ``exp``: the two differ by at most a few float32 ulps (about 1e-7 relative), which perturbs the
replayed transmittance, and so the gradient, at that level only; which contributions count comes from the
forward's per-pixel ends (``out_last``), not from the replayed alphas.

Arrays are float32 or float64 (one compiled specialisation each, cached on disk by ``cache=True``).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import types
from numba.extending import overload
from numpy.typing import NDArray

from pipeline.splat._project import ALPHA_THRESHOLD, MAX_ALPHA, TRANSMITTANCE_THRESHOLD

Arr = NDArray[np.floating]
IArr = NDArray[np.int64]

_A_T = ALPHA_THRESHOLD

_TAYLOR = tuple(1.0 / math.factorial(k) for k in range(16))
"""1/k! for k = 0..15: the Taylor coefficients of :func:`_exp_neg`."""


def kernel_constants(dtype: type[np.floating]) -> Arr:
    """The ``consts`` argument of the raster kernels for ``dtype`` (float32 or float64).

    ``[0.5, MAX_ALPHA, ALPHA_THRESHOLD, TRANSMITTANCE_THRESHOLD, 1, 6]``; the last is the sigma beyond which no
    contribution passes the alpha threshold (``exp(-6) = 0.0025 < 1/255`` for opacities <= 1), the clip of the
    argument of :func:`_exp_neg`.
    """
    return np.array([0.5, MAX_ALPHA, ALPHA_THRESHOLD, TRANSMITTANCE_THRESHOLD, 1.0, 6.0], dtype=dtype)


def _exp_neg(s: float) -> float:
    """``exp(-s)`` for ``0 <= s <= 6``, in the type of ``s`` (see the numba overload below)."""
    return math.exp(-s)


@numba.njit(cache=True, inline="always")
def _exp_neg_f64(s: float) -> float:
    """``exp(-s)``: ``exp(-s/8)`` by its degree-15 Taylor polynomial in float64, squared three times."""
    u = -(np.float64(s) * 0.125)
    p = _TAYLOR[15]
    for j in range(14, -1, -1):
        p = p * u + _TAYLOR[j]
    p = p * p
    p = p * p
    return p * p


# numba compares the overload's signature with the implementations' textually: no annotations on either.
@overload(_exp_neg, inline="always")
def _exp_neg_impl(s):  # type: ignore[no-untyped-def]
    """Branch-free ``exp(-s)``, so that loops calling it vectorise (libm's scalar ``exp`` call stops LLVM's
    vectoriser, and numba finds no SVML here).

    Over ``[0, 6]`` the truncation error of the polynomial is below 5e-16 relative and the three squarings
    multiply the rounding error by 8: 1e-14 relative in float64 (measured), and float32 arguments get the
    float64 result rounded once (6e-8 relative, within an ulp).
    """
    if isinstance(s, types.Float) and s.bitwidth == 32:

        def impl32(s):  # type: ignore[no-untyped-def]
            return np.float32(_exp_neg_f64(s))

        return impl32

    def impl64(s):  # type: ignore[no-untyped-def]
        return _exp_neg_f64(s)

    return impl64


@numba.njit(cache=True, parallel=True, nogil=True)
def bin_gaussians_by_camera(
    depths: Arr,
    visible: NDArray[np.bool_],
    rects: NDArray[np.int64],
    tiles_x: int,
    n_t: int,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Counting-sort the tile intersections of every camera's visible Gaussians by tile, in depth order within a
    tile; the cameras in parallel.

    A camera's tiles hold only its own Gaussians, so each camera sorts its visible Gaussians by depth (stable:
    ties in Gaussian order) and fills its own tile lists: the same arrays as one global stable depth sort of
    all ``camera * N + gaussian`` indices followed by a serial counting sort
    (:func:`pipeline.splat._torch_ref.bin_gaussians_torch`).

    Args:
        depths: (C, N) camera-frame depths.
        visible: (C, N) bool.
        rects: (C * N, 4) int64 half-open tile ranges ``(tx0, tx1, ty0, ty1)``.
        tiles_x: tiles per row.
        n_t: tiles per camera.

    Returns:
        ``(isect_offsets (C * n_t + 1,), flatten_ids (I,))``.
    """
    n_cams, n = depths.shape
    offsets = np.zeros(n_cams * n_t + 1, dtype=np.int64)
    for c in numba.prange(n_cams):  # counts: each camera writes its own tiles only
        base = c * n_t + 1
        for g in range(n):
            if visible[c, g]:
                r = c * n + g
                for ty in range(rects[r, 2], rects[r, 3]):
                    for tx in range(rects[r, 0], rects[r, 1]):
                        offsets[base + ty * tiles_x + tx] += 1
    for t in range(n_cams * n_t):
        offsets[t + 1] += offsets[t]
    ids = np.empty(offsets[n_cams * n_t], dtype=np.int64)
    for c in numba.prange(n_cams):
        idx = np.flatnonzero(visible[c])
        order = idx[np.argsort(depths[c][idx], kind="mergesort")]
        fill = offsets[c * n_t:(c + 1) * n_t].copy()
        for g in order:
            r = c * n + g
            for ty in range(rects[r, 2], rects[r, 3]):
                for tx in range(rects[r, 0], rects[r, 1]):
                    t = ty * tiles_x + tx
                    ids[fill[t]] = r
                    fill[t] += 1
    return offsets, ids


@numba.njit(cache=True, parallel=True, nogil=True)
def raster_fwd(
    xy: Arr,
    conic: Arr,
    opac: Arr,
    feat: Arr,
    ext: Arr,
    offsets: IArr,
    ids: IArr,
    n_cams: int,
    width: int,
    height: int,
    tile_size: int,
    out_f: Arr,
    out_t: Arr,
    out_last: IArr,
    consts: Arr,
    pcx: Arr,
    pcy: Arr,
) -> None:
    """Forward compositing (see module docstring).

    Args:
        xy: (C * N, 2) pixel centres of every (camera, Gaussian).
        conic: (C * N, 3) conics ``(a, b, c)``.
        opac: (N,) opacities.
        feat: (C * N, D) features.
        ext: (C * N, 2) half-widths of the alpha box in pixels.
        offsets: (C * tiles + 1,) int64 tile list starts.
        ids: (I,) int64 flat ``camera * N + gaussian`` index of each intersection (tile-list order); the
            kernels gather through it, so no per-intersection copies of the inputs are needed.
        n_cams: C.
        width: W.
        height: H.
        tile_size: tile edge in pixels.
        out_f: (C, H, W, D) output features (written).
        out_t: (C, H, W) output final transmittance (written).
        out_last: (C, H, W) int64 exclusive end index of each pixel's contributors (written).
        consts: (6,) :func:`kernel_constants` in the array dtype, so that float32 inputs are composited in
            float32 arithmetic.
        pcx: (W,) pixel-centre x coordinates ``j + 0.5`` in the array dtype.
        pcy: (H,) pixel-centre y coordinates ``i + 0.5``.
    """
    half = consts[0]
    a_max = consts[1]
    a_thr = consts[2]
    t_min = consts[3]
    one = consts[4]
    s_clip = consts[5]
    zero = one - one
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    n_t = tiles_x * tiles_y
    D = feat.shape[1]
    n_per_cam = opac.shape[0]
    dt = out_f.dtype
    for t in numba.prange(n_cams * n_t):
        cam = t // n_t
        tt = t - cam * n_t
        ty = tt // tiles_x
        x0 = (tt - ty * tiles_x) * tile_size
        y0 = ty * tile_size
        x1 = min(x0 + tile_size, width)
        y1 = min(y0 + tile_size, height)
        tw = x1 - x0
        npx = tw * (y1 - y0)
        start = offsets[t]
        end = offsets[t + 1]
        T = np.ones(npx, dtype=dt)
        live = np.ones(npx, dtype=dt)  # 1 until the pixel saturates, then 0
        acc = np.zeros((D, npx), dtype=dt)
        last = np.full(npx, end, dtype=np.int64)
        w_buf = np.empty(npx, dtype=dt)
        cx = np.empty(npx, dtype=dt)  # the tile's pixel centres and columns, row-major
        cy = np.empty(npx, dtype=dt)
        col = np.empty(npx, dtype=np.int64)
        for i in range(npx):
            col[i] = i % tw
            cx[i] = pcx[x0 + i % tw]
            cy[i] = pcy[y0 + i // tw]
        n_done = 0
        for k in range(start, end):
            if n_done == npx:
                break
            g = ids[k]
            gx = xy[g, 0]
            gy = xy[g, 1]
            ca = conic[g, 0]
            cb = conic[g, 1]
            cc = conic[g, 2]
            o = opac[g % n_per_cam]
            px_lo = max(x0, int(math.ceil(gx - ext[g, 0] - 0.5)))
            px_hi = min(x1 - 1, int(math.floor(gx + ext[g, 0] - 0.5)))
            py_lo = max(y0, int(math.ceil(gy - ext[g, 1] - 0.5)))
            py_hi = min(y1 - 1, int(math.floor(gy + ext[g, 1] - 0.5)))
            if px_hi < px_lo or py_hi < py_lo:
                continue
            j_lo = px_lo - x0
            j_hi = px_hi - x0
            # The box's whole tile rows as one contiguous span: one slice per Gaussian, a long branch-free loop.
            i0 = (py_lo - y0) * tw
            n_i = (py_hi - py_lo + 1) * tw
            T_s = T[i0:i0 + n_i]
            live_s = live[i0:i0 + n_i]
            last_s = last[i0:i0 + n_i]
            cx_s = cx[i0:i0 + n_i]
            cy_s = cy[i0:i0 + n_i]
            col_s = col[i0:i0 + n_i]
            n_term = 0
            for j in range(n_i):
                dx = gx - cx_s[j]
                dy = gy - cy_s[j]
                sigma = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                alpha = min(a_max, o * _exp_neg(min(max(sigma, zero), s_clip)))
                c = col_s[j]
                ok = (sigma >= zero) & (alpha >= a_thr) & (c >= j_lo) & (c <= j_hi)
                a = alpha * live_s[j] if ok else zero
                Ti = T_s[j]
                next_t = Ti * (one - a)
                term = (a > zero) & (next_t <= t_min)  # saturates here: not composited, ends the pixel
                a = zero if term else a
                w_buf[j] = a * Ti
                T_s[j] = Ti if term else next_t
                live_s[j] = zero if term else live_s[j]
                last_s[j] = k if term else last_s[j]
                n_term += 1 if term else 0
            n_done += n_term
            for d in range(D):
                f = feat[g, d]
                acc_s = acc[d, i0:i0 + n_i]
                for j in range(n_i):
                    acc_s[j] += w_buf[j] * f
        for i in range(npx):
            py = y0 + i // tw
            px = x0 + i % tw
            out_t[cam, py, px] = T[i]
            out_last[cam, py, px] = last[i]
            for d in range(D):
                out_f[cam, py, px, d] = acc[d, i]


@numba.njit(cache=True, parallel=True, nogil=True)
def raster_bwd(
    xy: Arr,
    conic: Arr,
    opac: Arr,
    feat: Arr,
    ext: Arr,
    offsets: IArr,
    ids: IArr,
    n_cams: int,
    width: int,
    height: int,
    tile_size: int,
    img_f: Arr,
    img_t: Arr,
    img_last: IArr,
    v_f: Arr,
    v_a: Arr,
    g_xy: Arr,
    g_conic: Arr,
    g_opac: Arr,
    g_feat: Arr,
    consts: Arr,
    pcx: Arr,
    pcy: Arr,
) -> None:
    """Backward of :func:`raster_fwd`: per-intersection gradients.

    Args:
        xy, conic, opac, feat, ext, offsets, ids, n_cams, width, height, tile_size: as :func:`raster_fwd`.
        img_f: (C, H, W, D) forward features.
        img_t: (C, H, W) forward final transmittance.
        img_last: (C, H, W) int64 forward contributor ends.
        v_f: (C, H, W, D) dL/dfeatures.
        v_a: (C, H, W) dL/dalpha (alpha = 1 - T_final).
        g_xy: (I, 2) output dL/dxy per intersection (written; :func:`scatter_isect_grads` sums them).
        g_conic: (I, 3) output dL/dconic per intersection (written).
        g_opac: (I,) output dL/dopacity per intersection (written).
        g_feat: (I, D) output dL/dfeat per intersection (written).
        consts, pcx, pcy: as :func:`raster_fwd`.

    For Gaussian k with transmittance T_k before it and S_k = sum_{j<=k} f_j w_j:
    dL/dalpha_k = v_f . (f_k T_k - (F - S_k) / (1 - alpha_k)) + v_a T_final / (1 - alpha_k).
    """
    half = consts[0]
    a_max = consts[1]
    a_thr = consts[2]
    one = consts[4]
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    n_t = tiles_x * tiles_y
    D = feat.shape[1]
    n_per_cam = opac.shape[0]
    for t in numba.prange(n_cams * n_t):
        cam = t // n_t
        tt = t - cam * n_t
        ty = tt // tiles_x
        x0 = (tt - ty * tiles_x) * tile_size
        y0 = ty * tile_size
        x1 = min(x0 + tile_size, width)
        y1 = min(y0 + tile_size, height)
        tw = x1 - x0
        npx = tw * (y1 - y0)
        start = offsets[t]
        end = offsets[t + 1]
        if end == start:
            continue
        T = np.ones(npx, dtype=img_f.dtype)
        S = np.zeros((npx, D), dtype=img_f.dtype)
        F = np.empty((npx, D), dtype=img_f.dtype)
        VF = np.empty((npx, D), dtype=img_f.dtype)
        VA = np.empty(npx, dtype=img_f.dtype)
        last = np.empty(npx, dtype=np.int64)
        k_stop = start
        for i in range(npx):
            py = y0 + i // tw
            px = x0 + i % tw
            last[i] = img_last[cam, py, px]
            k_stop = max(k_stop, last[i])
            VA[i] = v_a[cam, py, px] * img_t[cam, py, px]
            for d in range(D):
                F[i, d] = img_f[cam, py, px, d]
                VF[i, d] = v_f[cam, py, px, d]
        gf = np.zeros(D, dtype=img_f.dtype)
        for k in range(start, end):
            if k >= k_stop:
                g_xy[k, 0] = 0.0
                g_xy[k, 1] = 0.0
                g_conic[k, 0] = 0.0
                g_conic[k, 1] = 0.0
                g_conic[k, 2] = 0.0
                g_opac[k] = 0.0
                for d in range(D):
                    g_feat[k, d] = 0.0
                continue
            g = ids[k]
            gx = xy[g, 0]
            gy = xy[g, 1]
            ca = conic[g, 0]
            cb = conic[g, 1]
            cc = conic[g, 2]
            o = opac[g % n_per_cam]
            # Pixels with sigma beyond ln(255 o) (+ margin) are below the alpha threshold: skip exp there.
            sig_max = math.log(max(o, 1e-30) / _A_T) + 1e-5
            sx = 0.0
            sy = 0.0
            sa = 0.0
            sb = 0.0
            sc = 0.0
            so = 0.0
            for d in range(D):
                gf[d] = 0.0
            px_lo = max(x0, int(math.ceil(gx - ext[g, 0] - 0.5)))
            px_hi = min(x1 - 1, int(math.floor(gx + ext[g, 0] - 0.5)))
            py_lo = max(y0, int(math.ceil(gy - ext[g, 1] - 0.5)))
            py_hi = min(y1 - 1, int(math.floor(gy + ext[g, 1] - 0.5)))
            for py in range(py_lo, py_hi + 1):
                dy = gy - pcy[py]
                row = (py - y0) * tw - x0
                for px in range(px_lo, px_hi + 1):
                    i = row + px
                    if k >= last[i]:
                        continue
                    dx = gx - pcx[px]
                    sigma = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                    if sigma < 0.0 or sigma > sig_max:
                        continue
                    vis = math.exp(-sigma)
                    ao = o * vis
                    alpha = min(a_max, ao)
                    if alpha < a_thr:
                        continue
                    Ti = T[i]
                    w = alpha * Ti
                    ra = one / (one - alpha)
                    v_alpha = VA[i] * ra
                    for d in range(D):
                        fk = feat[g, d]
                        s_new = S[i, d] + fk * w
                        S[i, d] = s_new
                        v_alpha += VF[i, d] * (fk * Ti - (F[i, d] - s_new) * ra)
                        gf[d] += w * VF[i, d]
                    T[i] = Ti * (one - alpha)
                    if ao <= a_max:
                        v_sigma = -ao * v_alpha
                        so += vis * v_alpha
                        sa += 0.5 * dx * dx * v_sigma
                        sb += dx * dy * v_sigma
                        sc += 0.5 * dy * dy * v_sigma
                        sx += v_sigma * (ca * dx + cb * dy)
                        sy += v_sigma * (cb * dx + cc * dy)
            g_xy[k, 0] = sx
            g_xy[k, 1] = sy
            g_conic[k, 0] = sa
            g_conic[k, 1] = sb
            g_conic[k, 2] = sc
            g_opac[k] = so
            for d in range(D):
                g_feat[k, d] = gf[d]


@numba.njit(cache=True, nogil=True)
def scatter_isect_grads(
    ids: IArr,
    n_per_cam: int,
    g_xy: Arr,
    g_conic: Arr,
    g_opac: Arr,
    g_feat: Arr,
    out_xy: Arr,
    out_conic: Arr,
    out_opac: Arr,
    out_feat: Arr,
) -> None:
    """Sum per-intersection gradients into their (camera, Gaussian) rows, sequentially in intersection order.

    One thread and a fixed order: the sums do not depend on the thread count (like ``index_add_``).

    Args:
        ids: (I,) int64 flat ``camera * N + gaussian`` index of each intersection.
        n_per_cam: N.
        g_xy: (I, 2) per-intersection dL/dxy (from :func:`raster_bwd`).
        g_conic: (I, 3) per-intersection dL/dconic.
        g_opac: (I,) per-intersection dL/dopacity.
        g_feat: (I, D) per-intersection dL/dfeat.
        out_xy: (C * N, 2) written: dL/dxy.
        out_conic: (C * N, 3) written: dL/dconic.
        out_opac: (N,) written: dL/dopacity (summed over cameras too).
        out_feat: (C * N, D) written: dL/dfeat.
    """
    out_xy[:] = 0.0
    out_conic[:] = 0.0
    out_opac[:] = 0.0
    out_feat[:] = 0.0
    D = g_feat.shape[1]
    for k in range(ids.shape[0]):
        g = ids[k]
        out_xy[g, 0] += g_xy[k, 0]
        out_xy[g, 1] += g_xy[k, 1]
        out_conic[g, 0] += g_conic[k, 0]
        out_conic[g, 1] += g_conic[k, 1]
        out_conic[g, 2] += g_conic[k, 2]
        out_opac[g % n_per_cam] += g_opac[k]
        for d in range(D):
            out_feat[g, d] += g_feat[k, d]
