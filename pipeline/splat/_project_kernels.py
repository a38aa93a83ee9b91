"""Numba kernels of the ``cpu`` backend's projection: EWA splatting, culling, tile rectangles and SH colours.

The forward kernel is a scalar transcription of :func:`pipeline.splat._project.project_gaussians` and
:func:`pipeline.splat._project.sh_colors` (which stay the torch oracle); the backward kernel is their
hand-written derivative. Both run one Gaussian per ``prange`` iteration (looping the cameras inside it), so
every output row -- and every gradient row, summed over cameras in camera order -- is written by exactly one
iteration in a fixed order: results do not depend on the thread count or schedule.

Arithmetic stays in the arrays' dtype (float32 or float64): constants are cast with ``dtype.type`` (a bare
Python float would promote float32 expressions to float64), mirroring torch's scalar handling, so float32
results agree with the torch path to float32 rounding.

Gradients follow torch's autograd of the oracle, placeholders included: culled entries (``z`` outside the
near/far range or a non-positive 2D determinant) are evaluated at ``z = 1`` / ``det = 1`` like the oracle's
``torch.where``, and receive whatever gradient flows into them (normally none, as they touch no tile).
Viewmats and intrinsics get no gradient (the caller uses the torch path when they require one).
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from pipeline.splat._project import _SH_C0, _SH_C1, _SH_C2, _SH_C3, ALPHA_THRESHOLD

Arr = NDArray[np.floating]
Scalar = np.floating[Any]
"""A float32 or float64 scalar (the arrays' dtype inside the kernels)."""

N_SH_CONSTS = 14
"""Length of the ``shc`` argument: ``[C0, C1, C2[0..4], C3[0..6]]``."""


def sh_constants(dtype: type[np.floating]) -> Arr:
    """The ``shc`` argument of the kernels: (14,) SH basis constants in ``dtype``."""
    return np.array([_SH_C0, _SH_C1, *_SH_C2, *_SH_C3], dtype=dtype)


@numba.njit(cache=True, nogil=True, inline="always")
def _sh_basis(degree: int, x: Scalar, y: Scalar, z: Scalar, shc: Arr, out: Arr) -> None:
    """Real SH basis functions 1 .. (degree + 1)^2 - 1 (3DGS ordering, the oracle's signs) at (x, y, z).

    Args:
        degree: SH degree 1..3.
        x, y, z: unit viewing direction.
        shc: :func:`sh_constants`.
        out: (>= (degree + 1)^2,) written from index 1 (basis 0 is the constant ``shc[0]``). Operations are
            ordered like :func:`pipeline.splat._project.eval_sh`, so that ``res + out[k] * coeff`` rounds
            like the oracle's ``res +/- (C * ...) * coeff``.
    """
    ft = shc.dtype.type
    out[1] = -(shc[1] * y)
    out[2] = shc[1] * z
    out[3] = -(shc[1] * x)
    if degree > 1:
        xx = x * x
        yy = y * y
        zz = z * z
        out[4] = shc[2] * (x * y)
        out[5] = shc[3] * (y * z)
        out[6] = shc[4] * (ft(2.0) * zz - xx - yy)
        out[7] = shc[5] * (x * z)
        out[8] = shc[6] * (xx - yy)
        if degree > 2:
            out[9] = shc[7] * y * (ft(3.0) * xx - yy)
            out[10] = shc[8] * (x * y) * z
            out[11] = shc[9] * y * (ft(4.0) * zz - xx - yy)
            out[12] = shc[10] * z * (ft(2.0) * zz - ft(3.0) * xx - ft(3.0) * yy)
            out[13] = shc[11] * x * (ft(4.0) * zz - xx - yy)
            out[14] = shc[12] * z * (xx - yy)
            out[15] = shc[13] * x * (xx - ft(3.0) * yy)


@numba.njit(cache=True, nogil=True, inline="always")
def _sh_basis_vjp(
    degree: int, x: Scalar, y: Scalar, z: Scalar, shc: Arr, g: Arr
) -> tuple[Scalar, Scalar, Scalar]:
    """``sum_k g[k] * grad basis_k(x, y, z)`` over k = 1 .. (degree + 1)^2 - 1 (x, y, z as free variables).

    Args:
        degree: SH degree 1..3.
        x, y, z: unit viewing direction.
        shc: :func:`sh_constants`.
        g: (>= (degree + 1)^2,) dL/dbasis (index 0 unused).

    Returns:
        ``(dL/dx, dL/dy, dL/dz)``.
    """
    ft = shc.dtype.type
    gx = -shc[1] * g[3]
    gy = -shc[1] * g[1]
    gz = shc[1] * g[2]
    if degree > 1:
        xx = x * x
        yy = y * y
        zz = z * z
        gx += shc[2] * y * g[4]
        gy += shc[2] * x * g[4]
        gy += shc[3] * z * g[5]
        gz += shc[3] * y * g[5]
        c = shc[4] * g[6]
        gx += ft(-2.0) * c * x
        gy += ft(-2.0) * c * y
        gz += ft(4.0) * c * z
        gx += shc[5] * z * g[7]
        gz += shc[5] * x * g[7]
        c = shc[6] * g[8]
        gx += ft(2.0) * c * x
        gy += ft(-2.0) * c * y
        if degree > 2:
            c = shc[7] * g[9]  # y (3 xx - yy)
            gx += ft(6.0) * c * x * y
            gy += c * (ft(3.0) * xx - ft(3.0) * yy)
            c = shc[8] * g[10]  # x y z
            gx += c * y * z
            gy += c * x * z
            gz += c * x * y
            c = shc[9] * g[11]  # y (4 zz - xx - yy)
            gx += ft(-2.0) * c * x * y
            gy += c * (ft(4.0) * zz - xx - ft(3.0) * yy)
            gz += ft(8.0) * c * y * z
            c = shc[10] * g[12]  # z (2 zz - 3 xx - 3 yy)
            gx += ft(-6.0) * c * x * z
            gy += ft(-6.0) * c * y * z
            gz += c * (ft(6.0) * zz - ft(3.0) * xx - ft(3.0) * yy)
            c = shc[11] * g[13]  # x (4 zz - xx - yy)
            gx += c * (ft(4.0) * zz - ft(3.0) * xx - yy)
            gy += ft(-2.0) * c * x * y
            gz += ft(8.0) * c * x * z
            c = shc[12] * g[14]  # z (xx - yy)
            gx += ft(2.0) * c * x * z
            gy += ft(-2.0) * c * y * z
            gz += c * (xx - yy)
            c = shc[13] * g[15]  # x (xx - 3 yy)
            gx += c * (ft(3.0) * xx - ft(3.0) * yy)
            gy += ft(-6.0) * c * x * y
    return gx, gy, gz


@numba.njit(cache=True, nogil=True)
def _unit_quat_rotmat(q: Arr, R: Arr) -> tuple[Scalar, Scalar, Scalar, Scalar, Scalar, bool]:
    """Normalise the quaternion ``q`` (4,) ``(w, x, y, z)`` and write its rotation matrix into ``R`` (3, 3).

    Returns:
        ``(w, x, y, z, divisor, clamped)``: the unit quaternion, ``max(|q|, 1e-12)`` and whether the clamp was
        active (then the normalisation's derivative is a plain division), like ``quat_to_rotmat``.
    """
    ft = R.dtype.type
    one = ft(1.0)
    two = ft(2.0)
    nrm = ft(math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]))
    clamped = not nrm > ft(1e-12)
    div = ft(1e-12) if clamped else nrm
    w = q[0] / div
    x = q[1] / div
    y = q[2] / div
    z = q[3] / div
    R[0, 0] = one - two * (y * y + z * z)
    R[0, 1] = two * (x * y - w * z)
    R[0, 2] = two * (x * z + w * y)
    R[1, 0] = two * (x * y + w * z)
    R[1, 1] = one - two * (x * x + z * z)
    R[1, 2] = two * (y * z - w * x)
    R[2, 0] = two * (x * z - w * y)
    R[2, 1] = two * (y * z + w * x)
    R[2, 2] = one - two * (x * x + y * y)
    return w, x, y, z, div, clamped


@numba.njit(cache=True, nogil=True)
def _camera_terms(
    viewmats: Arr, Ks: Arr, width: int, height: int, cam_t: Arr, cam_pos: Arr
) -> None:
    """Per-camera constants shared by every Gaussian.

    Args:
        viewmats: (C, 4, 4) world -> camera.
        Ks: (C, 3, 3) intrinsics.
        width: W.
        height: H.
        cam_t: (C, 8) written: ``fx, fy, cx, cy, lim_x_neg, lim_x_pos, lim_y_neg, lim_y_pos`` (the 1.3 x
            tan(fov/2) clamp of the Jacobian's evaluation point, as in ``project_gaussians``).
        cam_pos: (C, 3) written: camera centres ``-R^T t`` in world coordinates (SH view directions).
    """
    ft = cam_t.dtype.type
    for c in range(viewmats.shape[0]):
        fx = Ks[c, 0, 0]
        fy = Ks[c, 1, 1]
        cx = Ks[c, 0, 2]
        cy = Ks[c, 1, 2]
        tan_fovx = ft(0.5 * width) / fx
        tan_fovy = ft(0.5 * height) / fy
        cam_t[c, 0] = fx
        cam_t[c, 1] = fy
        cam_t[c, 2] = cx
        cam_t[c, 3] = cy
        cam_t[c, 4] = cx / fx + ft(0.3) * tan_fovx
        cam_t[c, 5] = (ft(width) - cx) / fx + ft(0.3) * tan_fovx
        cam_t[c, 6] = cy / fy + ft(0.3) * tan_fovy
        cam_t[c, 7] = (ft(height) - cy) / fy + ft(0.3) * tan_fovy
        for i in range(3):
            cam_pos[c, i] = -(
                viewmats[c, 0, i] * viewmats[c, 0, 3]
                + viewmats[c, 1, i] * viewmats[c, 1, 3]
                + viewmats[c, 2, i] * viewmats[c, 2, 3]
            )


_BLOCK = 256
"""Gaussians per ``prange`` work item (scratch arrays are allocated once per block)."""


@numba.njit(cache=True, parallel=True, nogil=True)
def project_fwd(
    means: Arr,
    quats: Arr,
    scales: Arr,
    opac: Arr,
    viewmats: Arr,
    Ks: Arr,
    coeffs: Arr,
    shc: Arr,
    sh_degree: int,
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
    eps2d: float,
    tile_size: int,
    out_means2d: Arr,
    out_conics: Arr,
    out_depths: Arr,
    out_ext: Arr,
    out_radii: NDArray[np.int32],
    out_visible: NDArray[np.bool_],
    out_rects: NDArray[np.int64],
    out_colors: Arr,
) -> None:
    """EWA projection, culling, tile rectangles and (if ``sh_degree >= 0``) SH colours of every Gaussian.

    Args:
        means: (N, 3) world centres.
        quats: (N, 4) ``(w, x, y, z)`` rotations (normalised here).
        scales: (N, 3) linear scales.
        opac: (N,) opacities (culling and the opacity-aware extent only).
        viewmats: (C, 4, 4) world -> camera (OpenCV).
        Ks: (C, 3, 3) intrinsics.
        coeffs: (N, K, 3) SH coefficients (any shape when ``sh_degree < 0``).
        shc: (14,) :func:`sh_constants`.
        sh_degree: SH degree 0..3, or -1 to skip colours.
        width: W.
        height: H.
        near_plane: depths <= this are culled.
        far_plane: depths >= this are culled.
        eps2d: screen-space dilation (px^2).
        tile_size: tile edge in pixels.
        out_means2d: (C, N, 2) written: pixel centres.
        out_conics: (C, N, 3) written: inverse dilated 2D covariance ``(a, b, c)``.
        out_depths: (C, N) written: camera z.
        out_ext: (C, N, 2) written: ``alpha >= 1/255`` box half-widths (0 if culled).
        out_radii: (C, N, 2) int32 written: ``ceil(out_ext)``.
        out_visible: (C, N) bool written.
        out_rects: (C, N, 4) int64 written: half-open tile ranges ``(tx0, tx1, ty0, ty1)``.
        out_colors: (C, N, 3) written when ``sh_degree >= 0``: ``max(SH(dir) + 0.5, 0)``.
    """
    ft = means.dtype.type
    zero = ft(0.0)
    one = ft(1.0)
    half = ft(0.5)
    near = ft(near_plane)
    far = ft(far_plane)
    eps = ft(eps2d)
    a_thr = ft(ALPHA_THRESHOLD)
    margin_mul = ft(1.0 + 1e-4)
    margin_add = ft(1e-4)
    w_max = ft(width - 1)
    h_max = ft(height - 1)
    n_cams = viewmats.shape[0]
    N = means.shape[0]
    nb = (sh_degree + 1) * (sh_degree + 1)
    cam_t = np.empty((n_cams, 8), dtype=means.dtype)
    cam_pos = np.empty((n_cams, 3), dtype=means.dtype)
    _camera_terms(viewmats, Ks, width, height, cam_t, cam_pos)
    for b in numba.prange((N + _BLOCK - 1) // _BLOCK):
        Rq = np.empty((3, 3), dtype=means.dtype)
        M = np.empty((3, 3), dtype=means.dtype)
        A = np.empty((3, 3), dtype=means.dtype)
        basis = np.empty(16, dtype=means.dtype)
        for n in range(b * _BLOCK, min(N, (b + 1) * _BLOCK)):
            _unit_quat_rotmat(quats[n], Rq)
            for i in range(3):
                for j in range(3):
                    M[i, j] = Rq[i, j] * scales[n, j]
            o = opac[n]
            level = math.log(max(o / a_thr, one))  # sigma bound ln(255 o), >= 0
            for c in range(n_cams):
                fx = cam_t[c, 0]
                fy = cam_t[c, 1]
                cx = cam_t[c, 2]
                cy = cam_t[c, 3]
                p0 = means[n, 0] * viewmats[c, 0, 0] + means[n, 1] * viewmats[c, 0, 1]
                p0 = p0 + means[n, 2] * viewmats[c, 0, 2] + viewmats[c, 0, 3]
                p1 = means[n, 0] * viewmats[c, 1, 0] + means[n, 1] * viewmats[c, 1, 1]
                p1 = p1 + means[n, 2] * viewmats[c, 1, 2] + viewmats[c, 1, 3]
                z = means[n, 0] * viewmats[c, 2, 0] + means[n, 1] * viewmats[c, 2, 1]
                z = z + means[n, 2] * viewmats[c, 2, 2] + viewmats[c, 2, 3]
                valid = z > near and z < far
                zs = z if valid else one
                tx = zs * min(max(p0 / zs, -cam_t[c, 4]), cam_t[c, 5])
                ty = zs * min(max(p1 / zs, -cam_t[c, 6]), cam_t[c, 7])
                for i in range(3):
                    for j in range(3):
                        A[i, j] = viewmats[c, i, 0] * M[0, j] + viewmats[c, i, 1] * M[1, j]
                        A[i, j] = A[i, j] + viewmats[c, i, 2] * M[2, j]
                ju = fx / zs
                jux = fx * tx / (zs * zs)
                jv = fy / zs
                jvy = fy * ty / (zs * zs)
                sa = zero
                sb = zero
                sc = zero
                for j in range(3):
                    u = ju * A[0, j] - jux * A[2, j]
                    v = jv * A[1, j] - jvy * A[2, j]
                    sa += u * u
                    sb += u * v
                    sc += v * v
                sa = sa + eps
                sc = sc + eps
                det = sa * sc - sb * sb
                valid = valid and det > zero
                ds = det if valid else one
                mx = fx * p0 / zs + cx
                my = fy * p1 / zs + cy
                out_means2d[c, n, 0] = mx
                out_means2d[c, n, 1] = my
                out_conics[c, n, 0] = sc / ds
                out_conics[c, n, 1] = -sb / ds
                out_conics[c, n, 2] = sa / ds
                out_depths[c, n] = z
                # Opacity-aware screen extent and tile rectangle (no gradient).
                valid = valid and o >= a_thr
                ex = math.sqrt(ft(2.0) * level * max(sa, zero)) * margin_mul + margin_add
                ey = math.sqrt(ft(2.0) * level * max(sc, zero)) * margin_mul + margin_add
                lo_x = max(np.ceil(mx - ex - half), zero)
                lo_y = max(np.ceil(my - ey - half), zero)
                hi_x = min(np.floor(mx + ex - half), w_max)
                hi_y = min(np.floor(my + ey - half), h_max)
                valid = (
                    valid and lo_x <= hi_x and lo_y <= hi_y and math.isfinite(mx) and math.isfinite(my)
                )
                out_visible[c, n] = valid
                if valid:
                    out_ext[c, n, 0] = ex
                    out_ext[c, n, 1] = ey
                    out_radii[c, n, 0] = np.int32(np.ceil(ex))
                    out_radii[c, n, 1] = np.int32(np.ceil(ey))
                    out_rects[c, n, 0] = np.int64(lo_x) // tile_size
                    out_rects[c, n, 1] = np.int64(hi_x) // tile_size + 1
                    out_rects[c, n, 2] = np.int64(lo_y) // tile_size
                    out_rects[c, n, 3] = np.int64(hi_y) // tile_size + 1
                else:
                    out_ext[c, n, 0] = zero
                    out_ext[c, n, 1] = zero
                    out_radii[c, n, 0] = 0
                    out_radii[c, n, 1] = 0
                    for i in range(4):
                        out_rects[c, n, i] = 0
                if sh_degree >= 0:
                    if sh_degree > 0:
                        vx = means[n, 0] - cam_pos[c, 0]
                        vy = means[n, 1] - cam_pos[c, 1]
                        vz = means[n, 2] - cam_pos[c, 2]
                        dn = max(ft(math.sqrt(vx * vx + vy * vy + vz * vz)), ft(1e-12))
                        _sh_basis(sh_degree, vx / dn, vy / dn, vz / dn, shc, basis)
                    for ch in range(3):
                        res = shc[0] * coeffs[n, 0, ch]
                        for k in range(1, nb):
                            res += basis[k] * coeffs[n, k, ch]
                        out_colors[c, n, ch] = max(res + half, zero)


@numba.njit(cache=True, parallel=True, nogil=True)
def project_bwd(
    means: Arr,
    quats: Arr,
    scales: Arr,
    viewmats: Arr,
    Ks: Arr,
    coeffs: Arr,
    shc: Arr,
    sh_degree: int,
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
    eps2d: float,
    v_means2d: Arr,
    v_conics: Arr,
    v_depths: Arr,
    v_colors: Arr,
    g_means: Arr,
    g_quats: Arr,
    g_scales: Arr,
    g_coeffs: Arr,
) -> None:
    """Backward of :func:`project_fwd`'s differentiable outputs (means2d, conics, depths, colours).

    Args:
        means, quats, scales, viewmats, Ks, coeffs, shc, sh_degree, width, height, near_plane, far_plane,
            eps2d: as :func:`project_fwd`.
        v_means2d: (C, N, 2) dL/dmeans2d.
        v_conics: (C, N, 3) dL/dconics.
        v_depths: (C, N) dL/ddepths.
        v_colors: (C, N, 3) dL/dcolours (ignored when ``sh_degree < 0``).
        g_means: (N, 3) written: dL/dmeans.
        g_quats: (N, 4) written: dL/dquats.
        g_scales: (N, 3) written: dL/dscales.
        g_coeffs: (N, K, 3) written when ``sh_degree >= 0``: dL/dcoeffs (0 beyond the degree's coefficients).
    """
    ft = means.dtype.type
    zero = ft(0.0)
    one = ft(1.0)
    two = ft(2.0)
    half = ft(0.5)
    near = ft(near_plane)
    far = ft(far_plane)
    eps = ft(eps2d)
    n_cams = viewmats.shape[0]
    N = means.shape[0]
    nb = (sh_degree + 1) * (sh_degree + 1)
    cam_t = np.empty((n_cams, 8), dtype=means.dtype)
    cam_pos = np.empty((n_cams, 3), dtype=means.dtype)
    _camera_terms(viewmats, Ks, width, height, cam_t, cam_pos)
    for b in numba.prange((N + _BLOCK - 1) // _BLOCK):
        Rq = np.empty((3, 3), dtype=means.dtype)
        M = np.empty((3, 3), dtype=means.dtype)
        A = np.empty((3, 3), dtype=means.dtype)
        gA = np.empty((3, 3), dtype=means.dtype)
        gM = np.empty((3, 3), dtype=means.dtype)
        basis = np.empty(16, dtype=means.dtype)
        g_basis = np.empty(16, dtype=means.dtype)
        for n in range(b * _BLOCK, min(N, (b + 1) * _BLOCK)):
            qw, qx, qy, qz, qdiv, qclamped = _unit_quat_rotmat(quats[n], Rq)
            for i in range(3):
                for j in range(3):
                    M[i, j] = Rq[i, j] * scales[n, j]
                    gM[i, j] = zero
            gm0 = zero
            gm1 = zero
            gm2 = zero
            if sh_degree >= 0:
                for k in range(coeffs.shape[1]):
                    for ch in range(3):
                        g_coeffs[n, k, ch] = zero
            for c in range(n_cams):
                fx = cam_t[c, 0]
                fy = cam_t[c, 1]
                p0 = means[n, 0] * viewmats[c, 0, 0] + means[n, 1] * viewmats[c, 0, 1]
                p0 = p0 + means[n, 2] * viewmats[c, 0, 2] + viewmats[c, 0, 3]
                p1 = means[n, 0] * viewmats[c, 1, 0] + means[n, 1] * viewmats[c, 1, 1]
                p1 = p1 + means[n, 2] * viewmats[c, 1, 2] + viewmats[c, 1, 3]
                z = means[n, 0] * viewmats[c, 2, 0] + means[n, 1] * viewmats[c, 2, 1]
                z = z + means[n, 2] * viewmats[c, 2, 2] + viewmats[c, 2, 3]
                zvalid = z > near and z < far
                zs = z if zvalid else one
                xr = p0 / zs
                yr = p1 / zs
                in_x = xr > -cam_t[c, 4] and xr < cam_t[c, 5]
                in_y = yr > -cam_t[c, 6] and yr < cam_t[c, 7]
                txc = min(max(xr, -cam_t[c, 4]), cam_t[c, 5])
                tyc = min(max(yr, -cam_t[c, 6]), cam_t[c, 7])
                tx = zs * txc
                ty = zs * tyc
                for i in range(3):
                    for j in range(3):
                        A[i, j] = viewmats[c, i, 0] * M[0, j] + viewmats[c, i, 1] * M[1, j]
                        A[i, j] = A[i, j] + viewmats[c, i, 2] * M[2, j]
                zz = zs * zs
                ju = fx / zs
                jux = fx * tx / zz
                jv = fy / zs
                jvy = fy * ty / zz
                sa = zero
                sb = zero
                sc = zero
                for j in range(3):
                    u = ju * A[0, j] - jux * A[2, j]
                    v = jv * A[1, j] - jvy * A[2, j]
                    sa += u * u
                    sb += u * v
                    sc += v * v
                sa = sa + eps
                sc = sc + eps
                det = sa * sc - sb * sb
                dvalid = zvalid and det > zero
                ds = det if dvalid else one
                # conics = (sc, -sb, sa) / ds
                va = v_conics[c, n, 0]
                vb = v_conics[c, n, 1]
                vc = v_conics[c, n, 2]
                g_sa = vc / ds
                g_sb = -vb / ds
                g_sc = va / ds
                if dvalid:
                    g_ds = -(va * sc - vb * sb + vc * sa) / (ds * ds)
                    g_sa += g_ds * sc
                    g_sc += g_ds * sa
                    g_sb -= two * sb * g_ds
                # u = ju A0 - jux A2, v = jv A1 - jvy A2; sa = u.u, sb = u.v, sc = v.v
                g_ju = zero
                g_jux = zero
                g_jv = zero
                g_jvy = zero
                for j in range(3):
                    u = ju * A[0, j] - jux * A[2, j]
                    v = jv * A[1, j] - jvy * A[2, j]
                    gu = two * g_sa * u + g_sb * v
                    gv = two * g_sc * v + g_sb * u
                    gA[0, j] = ju * gu
                    gA[1, j] = jv * gv
                    gA[2, j] = -jux * gu - jvy * gv
                    g_ju += gu * A[0, j]
                    g_jux -= gu * A[2, j]
                    g_jv += gv * A[1, j]
                    g_jvy -= gv * A[2, j]
                # Jacobian entries -> tx, ty, zs
                g_tx = g_jux * fx / zz
                g_ty = g_jvy * fy / zz
                g_zs = -g_ju * fx / zz - g_jv * fy / zz
                g_zs -= two * (g_jux * fx * tx + g_jvy * fy * ty) / (zz * zs)
                # means2d = (fx p0 / zs + cx, fy p1 / zs + cy)
                vm0 = v_means2d[c, n, 0]
                vm1 = v_means2d[c, n, 1]
                g_p0 = vm0 * fx / zs
                g_p1 = vm1 * fy / zs
                g_zs -= (vm0 * fx * p0 + vm1 * fy * p1) / zz
                # tx = zs * clamp(p0 / zs)
                g_zs += g_tx * txc + g_ty * tyc
                if in_x:
                    g_p0 += g_tx
                    g_zs -= g_tx * xr
                if in_y:
                    g_p1 += g_ty
                    g_zs -= g_ty * yr
                g_z = v_depths[c, n]
                if zvalid:
                    g_z += g_zs
                # p = R m + t; A = R M
                for i in range(3):
                    g_mi = viewmats[c, 0, i] * g_p0 + viewmats[c, 1, i] * g_p1 + viewmats[c, 2, i] * g_z
                    if i == 0:
                        gm0 += g_mi
                    elif i == 1:
                        gm1 += g_mi
                    else:
                        gm2 += g_mi
                    for j in range(3):
                        gM[i, j] += (
                            viewmats[c, 0, i] * gA[0, j] + viewmats[c, 1, i] * gA[1, j] + viewmats[c, 2, i] * gA[2, j]
                        )
                if sh_degree >= 0:
                    dx = zero
                    dy = zero
                    dz = zero
                    vx = zero
                    vy = zero
                    vz = zero
                    dn = one
                    d_clamped = False
                    if sh_degree > 0:
                        vx = means[n, 0] - cam_pos[c, 0]
                        vy = means[n, 1] - cam_pos[c, 1]
                        vz = means[n, 2] - cam_pos[c, 2]
                        dnr = ft(math.sqrt(vx * vx + vy * vy + vz * vz))
                        d_clamped = not dnr > ft(1e-12)
                        dn = ft(1e-12) if d_clamped else dnr
                        dx = vx / dn
                        dy = vy / dn
                        dz = vz / dn
                    if sh_degree > 0:
                        _sh_basis(sh_degree, dx, dy, dz, shc, basis)
                    for k in range(1, nb):
                        g_basis[k] = zero
                    any_grad = False
                    for ch in range(3):
                        res = shc[0] * coeffs[n, 0, ch]
                        for k in range(1, nb):
                            res += basis[k] * coeffs[n, k, ch]
                        if res + half >= zero:  # clamp_min(., 0) passes the gradient where input >= 0
                            g_res = v_colors[c, n, ch]
                            any_grad = True
                            g_coeffs[n, 0, ch] += shc[0] * g_res
                            for k in range(1, nb):
                                g_coeffs[n, k, ch] += basis[k] * g_res
                                g_basis[k] += coeffs[n, k, ch] * g_res
                    g_dx = zero
                    g_dy = zero
                    g_dz = zero
                    if any_grad and sh_degree > 0:
                        g_dx, g_dy, g_dz = _sh_basis_vjp(sh_degree, dx, dy, dz, shc, g_basis)
                    if sh_degree > 0:
                        if not d_clamped:
                            dot = dx * g_dx + dy * g_dy + dz * g_dz
                            g_dx = g_dx - dx * dot
                            g_dy = g_dy - dy * dot
                            g_dz = g_dz - dz * dot
                        gm0 += g_dx / dn
                        gm1 += g_dy / dn
                        gm2 += g_dz / dn
            g_means[n, 0] = gm0
            g_means[n, 1] = gm1
            g_means[n, 2] = gm2
            # M = Rq diag(s)
            for j in range(3):
                g_scales[n, j] = gM[0, j] * Rq[0, j] + gM[1, j] * Rq[1, j] + gM[2, j] * Rq[2, j]
            G00 = gM[0, 0] * scales[n, 0]
            G01 = gM[0, 1] * scales[n, 1]
            G02 = gM[0, 2] * scales[n, 2]
            G10 = gM[1, 0] * scales[n, 0]
            G11 = gM[1, 1] * scales[n, 1]
            G12 = gM[1, 2] * scales[n, 2]
            G20 = gM[2, 0] * scales[n, 0]
            G21 = gM[2, 1] * scales[n, 1]
            G22 = gM[2, 2] * scales[n, 2]
            gw = two * (-qz * G01 + qy * G02 + qz * G10 - qx * G12 - qy * G20 + qx * G21)
            gx = two * (qy * G01 + qz * G02 + qy * G10 - two * qx * G11 - qw * G12 + qz * G20 + qw * G21)
            gx -= two * two * qx * G22
            gy = two * (-two * qy * G00 + qx * G01 + qw * G02 + qx * G10 + qz * G12 - qw * G20 + qz * G21)
            gy -= two * two * qy * G22
            gz = two * (-two * qz * G00 - qw * G01 + qx * G02 + qw * G10 - two * qz * G11 + qy * G12)
            gz += two * (qx * G20 + qy * G21)
            if not qclamped:
                dot = qw * gw + qx * gx + qy * gy + qz * gz
                gw = gw - qw * dot
                gx = gx - qx * dot
                gy = gy - qy * dot
                gz = gz - qz * dot
            g_quats[n, 0] = gw / qdiv
            g_quats[n, 1] = gx / qdiv
            g_quats[n, 2] = gy / qdiv
            g_quats[n, 3] = gz / qdiv
