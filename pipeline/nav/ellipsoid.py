"""Point/sphere-to-ellipsoid distance for Gaussian splats (SAFER-Splat; GSplatVNM eq. 1).

Each Gaussian ``i`` becomes the ellipsoid ``E_i = {x : (x - mu_i)^T R_i S_i^-2 R_i^T (x - mu_i) <= 1}`` with
semi-axes
``S_i = confidence_scale * scales_i`` (``scales`` are the *linear* 3DGS standard deviations, i.e. ``exp`` of
the
stored log-scales; ``confidence_scale = 1`` is the 1-sigma ellipsoid used by SAFER-Splat's code).

Distance kernel (Eberly, "Distance from a point to an ellipse, an ellipsoid, or a hyperellipsoid"): the axes
are sorted
descending (R's columns permuted alike), the query is expressed in the ellipsoid frame ``p^ = R^T (p - mu)``
and
reflected into the first octant (``F = diag(sign(p^))``, GSplatVNM's reflection matrix); the closest point
satisfies
``x_k = r_k p^_k / (t + r_k)`` with ``r_k = (s_k / s_min)^2`` and ``t`` the root of
``sum_k (r_k z_k / (t + r_k))^2 - 1`` (``z = p^ / s``), found by vectorised bisection on
``[z_min - 1, ||r z|| - 1]`` (outside) or ``[z_min - 1, 0]`` (inside).

**Sign convention**: the returned value is the *signed Euclidean* distance to the ellipsoid surface: positive
outside, ``0`` on the surface, and ``-(distance to the surface)`` for points inside (so ``-s_min`` at the
centre).
Note the paper's ``d_i`` is the *squared* distance of eq. (1); this module returns the (signed) distance
itself.
A sphere of radius ``r`` centred at ``p`` collides with ``E_i`` iff ``signed_distance <= r``.

Spatial pruning: the Gaussians are bucketed by their largest semi-axis (powers of two) and each bucket gets a
``scipy.spatial.cKDTree`` on its centres. For every Gaussian, ``d_i(p) >= ||p - mu_i|| - a_max_i`` (inside and
outside), so only centres within ``D_up + A_b`` of ``p`` can beat an upper bound ``D_up`` (the exact distance
to the
``k`` nearest centres), where ``A_b`` is the bucket's largest semi-axis. The pruned answer equals brute force.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from pipeline.nav.errors import NavInputError

F64 = NDArray[np.float64]
I64 = NDArray[np.intp]
BoolA = NDArray[np.bool_]

# Axes flatter than this fraction of the Gaussian's largest axis are floored to it (bounds the bisection
# range;
# changes distances by at most 1e-4 * a_max).
_AXIS_FLOOR_RATIO = 1e-4
# Zero coordinates in the reflected frame are lifted to this fraction of the axis (avoids the degenerate
# branches of
# Eberly's method; shifts the query by < 1e-9 * axis).
_COORD_EPS_RATIO = 1e-9
_BISECTION_STEPS = 64
_PAIR_CHUNK = 1 << 18


def quat_wxyz_to_rotmat(quats: F64) -> F64:
    """Rotation matrices of (not necessarily unit) quaternions in gsplat order ``(w, x, y, z)``.

    Args:
        quats: (N, 4) quaternions ``(w, x, y, z)``.

    Returns:
        (N, 3, 3) float64 rotation matrices.

    Raises:
        NavInputError: if a quaternion has (near) zero norm.
    """
    q = np.asarray(quats, dtype=np.float64)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(norm < 1e-12):
        raise NavInputError(f"quats: {int(np.sum(norm < 1e-12))} quaternion(s) have zero norm")
    w, x, y, z = (q / norm).T
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def signed_distance_local(p_local: F64, axes_sorted: F64) -> tuple[F64, F64]:
    """Signed distance from points to origin-centred, axis-aligned ellipsoids (the vectorised Eberly kernel).

    Args:
        p_local: (K, 3) query points in each ellipsoid's frame (any octant).
        axes_sorted: (K, 3) semi-axes sorted descending per row, all > 0.

    Returns:
        (signed, closest): (K,) signed Euclidean distance (negative inside, see module docstring) and (K, 3)
        the
        closest surface point in the same local frame.
    """
    sign = np.where(p_local < 0.0, -1.0, 1.0)
    e = axes_sorted
    y = np.maximum(np.abs(p_local), _COORD_EPS_RATIO * e)
    z = y / e
    g = np.einsum("ij,ij->i", z, z) - 1.0
    r = (e / e[:, 2:3]) ** 2
    n = r * z
    s0 = z[:, 2] - 1.0
    s1 = np.where(g < 0.0, 0.0, np.linalg.norm(n, axis=1) - 1.0)
    for _ in range(_BISECTION_STEPS):
        s = 0.5 * (s0 + s1)
        ratio = n / (s[:, None] + r)
        f = np.einsum("ij,ij->i", ratio, ratio) - 1.0
        right = f > 0.0
        s0 = np.where(right, s, s0)
        s1 = np.where(right, s1, s)
    s = 0.5 * (s0 + s1)
    x = r * y / (s[:, None] + r)
    dist = np.linalg.norm(x - y, axis=1)
    return np.where(g < 0.0, -dist, dist), x * sign


@dataclass(frozen=True)
class EllipsoidConfig:
    """How Gaussians become collision ellipsoids.

    Attributes:
        confidence_scale: semi-axes = confidence_scale * scales (1.0 = 1 sigma, as SAFER-Splat's code).
        opacity_min: Gaussians with opacity below this are dropped (0 keeps all; opacities are post-sigmoid).
        knn_seed: number of nearest centres whose exact distance seeds the pruning upper bound.
    """

    confidence_scale: float = 1.0
    opacity_min: float = 0.0
    knn_seed: int = 4

    def __post_init__(self) -> None:
        if not (self.confidence_scale > 0 and math.isfinite(self.confidence_scale)):
            raise NavInputError(f"confidence_scale must be finite and > 0, got {self.confidence_scale}")
        if not 0.0 <= self.opacity_min <= 1.0:
            raise NavInputError(f"opacity_min must be in [0, 1], got {self.opacity_min}")
        if self.knn_seed < 1:
            raise NavInputError(f"knn_seed must be >= 1, got {self.knn_seed}")


@dataclass(frozen=True)
class _Bucket:
    index: I64  # (Nb,) indices into the set
    tree: cKDTree
    bound: float  # largest semi-axis in the bucket


class EllipsoidSet:
    """Collision ellipsoids of a splat with KD-tree pruning (immutable after construction).

    Attributes:
        centers: (N, 3) ellipsoid centres.
        rotations: (N, 3, 3) rotations whose columns are the (sorted) principal axes.
        axes: (N, 3) semi-axes sorted descending.
    """

    def __init__(self, centers: F64, rotations: F64, axes: F64, knn_seed: int = 4) -> None:
        """Build from already-sorted data; use :meth:`from_gaussians` instead.

        Args:
            centers: (N, 3) centres.
            rotations: (N, 3, 3) rotations, columns matching ``axes``.
            axes: (N, 3) semi-axes sorted descending, > 0.
            knn_seed: nearest centres used for the pruning upper bound.
        """
        self.centers = np.ascontiguousarray(centers, dtype=np.float64)
        self.rotations = np.ascontiguousarray(rotations, dtype=np.float64)
        self.axes = np.ascontiguousarray(axes, dtype=np.float64)
        self.knn_seed = int(knn_seed)
        n = self.centers.shape[0]
        self._tree = cKDTree(self.centers) if n else None
        self._buckets: list[_Bucket] = []
        if n:
            a_max = self.axes[:, 0]
            level = np.floor(np.log2(a_max / a_max.min())).astype(np.int64)
            for lv in np.unique(level):
                idx = np.flatnonzero(level == lv)
                self._buckets.append(_Bucket(idx, cKDTree(self.centers[idx]), float(a_max[idx].max())))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_gaussians(
        cls,
        means: F64,
        quats_wxyz: F64,
        scales: F64,
        opacities: F64 | None = None,
        cfg: EllipsoidConfig | None = None,
        world_from_splat: tuple[float, F64, F64] | None = None,
    ) -> EllipsoidSet:
        """Convert Gaussians to collision ellipsoids.

        Args:
            means: (N, 3) Gaussian centres (splat frame).
            quats_wxyz: (N, 4) rotations, gsplat order ``(w, x, y, z)``.
            scales: (N, 3) linear standard deviations (> 0), not log-scales.
            opacities: (N,) post-sigmoid opacities in [0, 1]; required when ``cfg.opacity_min > 0``.
            cfg: conversion settings (default :class:`EllipsoidConfig`).
            world_from_splat: optional similarity ``(s, R (3, 3), t (3,))`` mapping splat coordinates to world
                metres, ``x_w = s R x + t`` (e.g. the SfM->world alignment); distances are then in metres.

        Returns:
            The ellipsoid set.

        Raises:
            NavInputError: on wrong shapes, non-finite values, non-positive scales or missing opacities.
        """
        cfg = cfg or EllipsoidConfig()
        mu = _as_array("means", means, (-1, 3))
        q = _as_array("quats_wxyz", quats_wxyz, (mu.shape[0], 4))
        sc = _as_array("scales", scales, (mu.shape[0], 3))
        if np.any(sc <= 0):
            raise NavInputError(
                "scales: must be linear standard deviations > 0 (got a value <= 0; pass exp(log))"
            )
        keep = np.ones(mu.shape[0], dtype=bool)
        if opacities is not None:
            op = _as_array("opacities", opacities, (mu.shape[0],))
            keep &= op >= cfg.opacity_min
        elif cfg.opacity_min > 0:
            raise NavInputError("opacities: required when opacity_min > 0")
        mu, q, sc = mu[keep], q[keep], sc[keep]
        R = quat_wxyz_to_rotmat(q) if len(q) else np.zeros((0, 3, 3))
        if world_from_splat is not None:
            s, Rw, t = world_from_splat
            Rw = _as_array("world_from_splat.R", Rw, (3, 3))
            t = _as_array("world_from_splat.t", t, (3,))
            if not s > 0:
                raise NavInputError(f"world_from_splat.s must be > 0, got {s}")
            mu = s * mu @ Rw.T + t
            R = np.einsum("ij,njk->nik", Rw, R)
            sc = s * sc
        axes = cfg.confidence_scale * sc
        order = np.argsort(-axes, axis=1, kind="stable")
        axes = np.take_along_axis(axes, order, axis=1)
        axes = np.maximum(axes, _AXIS_FLOOR_RATIO * axes[:, :1])
        R = np.take_along_axis(R, order[:, None, :], axis=2)
        return cls(mu, R, axes, cfg.knn_seed)

    @classmethod
    def from_splat(cls, model: Any, confidence_scale: float = 1.0, opacity_min: float = 0.0) -> EllipsoidSet:
        """The collision ellipsoids of a :class:`~pipeline.splat.model.GaussianModel` (its stored log-scales and
        opacity logits activated), in the splat's frame."""
        return cls.from_gaussians(
            model.means.detach().numpy().astype(np.float64), model.quats.detach().numpy().astype(np.float64),
            np.exp(model.log_scales.detach().numpy().astype(np.float64)),
            1.0 / (1.0 + np.exp(-model.opacity_logits.detach().numpy().astype(np.float64))),
            EllipsoidConfig(confidence_scale=confidence_scale, opacity_min=opacity_min))

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    def subset(self, mask: BoolA) -> EllipsoidSet:
        """A new set holding the ellipsoids where ``mask`` (N,) is true."""
        return EllipsoidSet(self.centers[mask], self.rotations[mask], self.axes[mask], self.knn_seed)

    def z_extent(self) -> tuple[F64, F64]:
        """Exact vertical extent of every ellipsoid.

        Returns:
            (z_lo, z_hi): (N,) lowest and highest z of each ellipsoid (half-extent ``sqrt(sum_k (R_zk
            a_k)^2)``).
        """
        half = np.linalg.norm(self.rotations[:, 2, :] * self.axes, axis=1)
        return self.centers[:, 2] - half, self.centers[:, 2] + half

    def in_band(self, z_min: float, z_max: float) -> EllipsoidSet:
        """The ellipsoids that intersect the horizontal slab ``z_min <= z <= z_max``."""
        lo, hi = self.z_extent()
        return self.subset((hi >= z_min) & (lo <= z_max))

    # ------------------------------------------------------------------ distances
    def pair_distance(self, points: F64, gauss_idx: I64, point_idx: I64 | None = None) -> F64:
        """Signed distance for explicit (point, ellipsoid) pairs.

        Args:
            points: (M, 3) query points.
            gauss_idx: (K,) ellipsoid indices.
            point_idx: (K,) point indices (default ``arange(M)`` with K == M).

        Returns:
            (K,) signed distances (negative inside).
        """
        p = points if point_idx is None else points[point_idx]
        d = p - self.centers[gauss_idx]
        local = np.einsum("kji,kj->ki", self.rotations[gauss_idx], d)
        return signed_distance_local(local, self.axes[gauss_idx])[0]

    def min_distance(self, points: F64, prune: bool = True) -> F64:
        """Signed distance from each point to the nearest ellipsoid surface (the splat's ``d_min``).

        Args:
            points: (M, 3) query points (same frame/units as the set).
            prune: use the KD-tree bound (exactly the brute-force answer, much faster); False = all pairs.

        Returns:
            (M,) signed distance (negative inside some ellipsoid); ``+inf`` if the set is empty.
        """
        pts = _as_array("points", points, (-1, 3))
        out = np.full(pts.shape[0], np.inf)
        if len(self) == 0 or pts.shape[0] == 0:
            return out
        if not prune:
            for pi, gi in _all_pairs(pts.shape[0], len(self)):
                np.minimum.at(out, pi, self.pair_distance(pts, gi, pi))
            return out
        assert self._tree is not None
        k = min(self.knn_seed, len(self))
        _, nn = self._tree.query(pts, k=k)
        nn = np.asarray(nn).reshape(pts.shape[0], k)
        pi = np.repeat(np.arange(pts.shape[0]), k)
        np.minimum.at(out, pi, self.pair_distance(pts, nn.ravel(), pi))
        for b in self._buckets:
            radius = out + b.bound
            live = np.flatnonzero(radius >= 0)
            if live.size == 0:
                continue
            for pi, gi in _ball_pairs(b.tree, pts[live], radius[live]):
                pi = live[pi]
                np.minimum.at(out, pi, self.pair_distance(pts, b.index[gi], pi))
        return out

    def sphere_collides(self, centers: F64, radius: float) -> BoolA:
        """Whether spheres of radius ``radius`` at ``centers`` touch any ellipsoid (``d_min <= radius``).

        Args:
            centers: (M, 3) sphere centres.
            radius: sphere radius (>= 0), same units as the set.

        Returns:
            (M,) bool, True where the sphere collides.

        Raises:
            NavInputError: if ``radius`` is negative or not finite.
        """
        pts = _as_array("centers", centers, (-1, 3))
        if not (radius >= 0 and math.isfinite(radius)):
            raise NavInputError(f"radius must be finite and >= 0, got {radius}")
        hit = np.zeros(pts.shape[0], dtype=bool)
        if len(self) == 0:
            return hit
        for b in self._buckets:
            todo = np.flatnonzero(~hit)
            if todo.size == 0:
                break
            for pi, gi in _ball_pairs(b.tree, pts[todo], np.full(todo.size, radius + b.bound)):
                pi = todo[pi]
                g = b.index[gi]
                dc = np.linalg.norm(pts[pi] - self.centers[g], axis=1)
                sure = dc <= radius + self.axes[g, 2]  # d <= ||p - mu|| - a_min
                hit[pi[sure]] = True
                maybe = ~sure & (dc <= radius + self.axes[g, 0]) & ~hit[pi]
                if np.any(maybe):
                    d = self.pair_distance(pts, g[maybe], pi[maybe])
                    hit[pi[maybe][d <= radius]] = True
        return hit


def min_distance(points: F64, ellipsoids: EllipsoidSet, prune: bool = True) -> F64:
    """Signed distance (M,) from points (M, 3) to the nearest ellipsoid; see
    :meth:`EllipsoidSet.min_distance`."""
    return ellipsoids.min_distance(points, prune=prune)


def sphere_collides(centers: F64, radius: float, ellipsoids: EllipsoidSet) -> BoolA:
    """Collision predicate (M,) for spheres at centers (M, 3); see :meth:`EllipsoidSet.sphere_collides`."""
    return ellipsoids.sphere_collides(centers, radius)


# ---------------------------------------------------------------------- helpers
def _as_array(name: str, a: object, shape: tuple[int, ...]) -> F64:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != len(shape) or any(s not in (-1, d) for s, d in zip(shape, arr.shape, strict=True)):
        raise NavInputError(f"{name}: expected shape {shape} (-1 = any), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise NavInputError(f"{name}: contains non-finite values")
    return arr


def _all_pairs(m: int, n: int) -> Iterator[tuple[I64, I64]]:
    rows = max(1, _PAIR_CHUNK // max(n, 1))
    for start in range(0, m, rows):
        stop = min(m, start + rows)
        pi = np.repeat(np.arange(start, stop), n)
        gi = np.tile(np.arange(n), stop - start)
        yield pi, gi


def _ball_pairs(tree: cKDTree, pts: F64, radius: F64) -> Iterator[tuple[I64, I64]]:
    """(point index, tree index) pairs with ``||p - c|| <= radius[p]``, in chunks."""
    rows = 4096
    for start in range(0, pts.shape[0], rows):
        stop = min(pts.shape[0], start + rows)
        lists = tree.query_ball_point(pts[start:stop], radius[start:stop], return_sorted=False)
        lens = np.fromiter((len(x) for x in lists), dtype=np.intp, count=len(lists))
        total = int(lens.sum())
        if total == 0:
            continue
        gi = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.intp, count=total)
        pi = np.repeat(np.arange(start, stop), lens)
        for s in range(0, total, _PAIR_CHUNK):
            yield pi[s : s + _PAIR_CHUNK], gi[s : s + _PAIR_CHUNK]
