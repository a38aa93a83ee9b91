"""2D traversability grid from a mesh, inflated by the robot radius; geodesic distances and reachability.

Cell ``(i, j)`` covers ``x in [ox + j r, ox + (j+1) r)``, ``y in [oy + i r, oy + (i+1) r)``
(row = y, column = x; the layout of a Foxglove Grid with its pose at ``origin``).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from pipeline.sim.errors import ConfigError, NoFreeSpaceError
from pipeline.sim.pathfind import backtrack, dijkstra

if TYPE_CHECKING:
    from pipeline.sim.scenes import Scene

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]


def _band_segments(P: F64, z0: float, z1: float) -> tuple[F64, F64]:
    """Boundary segments (xy) of triangles clipped to the slab z0 <= z <= z1.

    Args:
        P: (T, 3, 3) triangle vertices.
        z0, z1: slab bounds.

    Returns:
        (A, B): (S, 2) segment endpoints.
    """
    A_list, B_list = [], []
    for e in range(3):
        p, q = P[:, e], P[:, (e + 1) % 3]
        dz = q[:, 2] - p[:, 2]
        flat = np.abs(dz) < 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = np.where(flat, 0.0, (z0 - p[:, 2]) / dz)
            tb = np.where(flat, 1.0, (z1 - p[:, 2]) / dz)
        lo = np.clip(np.minimum(ta, tb), 0.0, 1.0)
        hi = np.clip(np.maximum(ta, tb), 0.0, 1.0)
        inband_flat = flat & (p[:, 2] >= z0) & (p[:, 2] <= z1)
        ok = np.where(flat, inband_flat, hi > lo)
        lo, hi = np.where(flat, 0.0, lo), np.where(flat, 1.0, hi)
        A_list.append((p + lo[:, None] * (q - p))[ok, :2])
        B_list.append((p + hi[:, None] * (q - p))[ok, :2])
    for c in (z0, z1):  # where the triangle crosses the slab's planes
        pts = np.full((P.shape[0], 3, 2), np.nan)
        for e in range(3):
            p, q = P[:, e], P[:, (e + 1) % 3]
            dz = q[:, 2] - p[:, 2]
            okdz = np.abs(dz) > 1e-12
            s = np.where(okdz, (c - p[:, 2]) / np.where(okdz, dz, 1.0), -1.0)
            ok = okdz & (s >= 0.0) & (s <= 1.0)
            pts[ok, e] = (p + s[:, None] * (q - p))[ok, :2]
        valid = ~np.isnan(pts[..., 0])
        cnt = valid.sum(axis=1)
        sel = cnt >= 2
        order = np.argsort(~valid, axis=1, kind="stable")
        first = np.take_along_axis(pts, order[:, :1, None].repeat(2, axis=2), axis=1)[:, 0]
        second = np.take_along_axis(pts, order[:, 1:2, None].repeat(2, axis=2), axis=1)[:, 0]
        A_list.append(first[sel])
        B_list.append(second[sel])
    return np.concatenate(A_list), np.concatenate(B_list)


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """Traversability of the floor for a circular robot.

    Attributes:
        origin: (x, y) world position of the grid's corner (cell (0, 0) lower-left corner).
        resolution: cell size (m).
        robot_radius: inflation radius (m).
        z_band: height band (m) whose geometry blocks the robot.
        obstacle: (H, W) bool, geometry in the band or no floor under the cell.
        clearance: (H, W) float32, distance (m) from the cell centre to the nearest obstacle cell centre.
        free: (H, W) bool, cells where the robot's centre may be (floor, clearance > radius).
        labels: (H, W) int32 8-connected components of ``free`` (0 = not free).
    """

    origin: tuple[float, float]
    resolution: float
    robot_radius: float
    z_band: tuple[float, float]
    obstacle: NDArray[np.bool_]
    clearance: F32
    free: NDArray[np.bool_]
    labels: NDArray[np.int32]
    _cache: OrderedDict[tuple[float, float], F64] = field(default_factory=OrderedDict, repr=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_scene(
        cls,
        scene: Scene,
        robot_radius: float,
        resolution: float = 0.05,
        z_band: tuple[float, float] = (0.05, 1.0),
    ) -> OccupancyGrid:
        """Slice the scene's mesh over ``z_band`` and inflate by ``robot_radius``.

        Args:
            scene: the scene.
            robot_radius: robot radius (m).
            resolution: cell size (m).
            z_band: (low, high) height band (m) of the robot body.

        Returns:
            The grid.

        Raises:
            ConfigError: non-positive resolution/radius or an empty band.
        """
        return cls.from_mesh(
            scene.vertices,
            scene.triangles,
            robot_radius,
            resolution,
            z_band,
            solid_backfaces=scene.info.get("family") in ("eval", "train"),
        )

    @classmethod
    def from_mesh(
        cls,
        vertices: NDArray[Any],
        triangles: NDArray[Any],
        robot_radius: float,
        resolution: float = 0.05,
        z_band: tuple[float, float] = (0.05, 1.0),
        pad: float = 0.3,
        solid_backfaces: bool = True,
    ) -> OccupancyGrid:
        """Like :meth:`from_scene` from raw arrays ((V, 3) positions, (T, 3) indices).

        With ``solid_backfaces`` (meshes with consistent outward normals, like the procedural scenes), a cell
        whose upward ray first hits a surface from behind lies inside a closed object and is an obstacle.
        """
        import open3d as o3d

        if resolution <= 0:
            raise ConfigError(f"resolution must be > 0, got {resolution}")
        if robot_radius < 0:
            raise ConfigError(f"robot_radius must be >= 0, got {robot_radius}")
        z0, z1 = float(z_band[0]), float(z_band[1])
        if not z1 > z0:
            raise ConfigError(f"z_band must be (low, high) with high > low, got {z_band}")
        V = np.asarray(vertices, dtype=np.float64)
        T = np.asarray(triangles, dtype=np.int64)
        lo = V[:, :2].min(axis=0) - pad
        hi = V[:, :2].max(axis=0) + pad
        W = int(math.ceil((hi[0] - lo[0]) / resolution))
        H = int(math.ceil((hi[1] - lo[1]) / resolution))
        ox, oy = float(lo[0]), float(lo[1])
        xs = ox + (np.arange(W) + 0.5) * resolution
        ys = oy + (np.arange(H) + 0.5) * resolution
        gx, gy = np.meshgrid(xs, ys)
        n = H * W
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor.from_numpy(V.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor.from_numpy(T.astype(np.int32))
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(mesh)
        rays = np.zeros((2 * n, 6), dtype=np.float32)
        rays[:n, 0], rays[:n, 1], rays[:n, 2], rays[:n, 5] = gx.ravel(), gy.ravel(), z0, 1.0
        rays[n:, 0], rays[n:, 1], rays[n:, 2], rays[n:, 5] = gx.ravel(), gy.ravel(), z0, -1.0
        ans = rs.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t = ans["t_hit"].numpy()
        overhead = (t[:n] <= (z1 - z0)).reshape(H, W)
        if solid_backfaces:
            nz = ans["primitive_normals"].numpy()[:n, 2]
            overhead |= (np.isfinite(t[:n]) & (nz > 0.0)).reshape(H, W)
        floor = (t[n:] <= z0 + 0.1).reshape(H, W)
        obstacle = overhead | ~floor
        # Boundaries of the triangles inside the band (vertical surfaces project onto lines).
        P = V[T]
        zmin, zmax = P[:, :, 2].min(axis=1), P[:, :, 2].max(axis=1)
        inb = (zmax >= z0) & (zmin <= z1)
        if inb.any():
            A, B = _band_segments(P[inb], z0, z1)
            L = np.linalg.norm(B - A, axis=1)
            k = np.ceil(L / (0.5 * resolution)).astype(np.int64) + 1
            seg = np.repeat(np.arange(len(A)), k)
            start = np.repeat(np.cumsum(k) - k, k)
            s = (np.arange(k.sum()) - start) / np.maximum(np.repeat(k, k) - 1, 1)
            pts = A[seg] + s[:, None] * (B - A)[seg]
            jj = np.floor((pts[:, 0] - ox) / resolution).astype(np.int64)
            ii = np.floor((pts[:, 1] - oy) / resolution).astype(np.int64)
            ok = (ii >= 0) & (ii < H) & (jj >= 0) & (jj < W)
            obstacle[ii[ok], jj[ok]] = True
        return cls.from_obstacles(obstacle, (ox, oy), resolution, robot_radius, (z0, z1))

    @classmethod
    def from_obstacles(
        cls,
        obstacle: NDArray[np.bool_],
        origin: tuple[float, float],
        resolution: float,
        robot_radius: float,
        z_band: tuple[float, float] = (0.05, 1.0),
    ) -> OccupancyGrid:
        """Build a grid from a raw obstacle mask ((H, W) bool); inflation and components are computed here."""
        obstacle = np.asarray(obstacle, dtype=bool)
        if obstacle.any():
            clearance = (ndimage.distance_transform_edt(~obstacle) * resolution).astype(np.float32)
        else:
            clearance = np.full(obstacle.shape, np.inf, dtype=np.float32)
        free = (clearance - 0.5 * resolution >= robot_radius) & ~obstacle
        labels, _ = ndimage.label(free, structure=np.ones((3, 3), dtype=bool))
        return cls(
            (float(origin[0]), float(origin[1])),
            float(resolution),
            float(robot_radius),
            (float(z_band[0]), float(z_band[1])),
            obstacle,
            clearance,
            free,
            labels.astype(np.int32),
        )

    # ------------------------------------------------------------------ geometry helpers
    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) = (rows along y, columns along x)."""
        return self.free.shape  # type: ignore[return-value]

    def world_to_cell(self, x: float | F64, y: float | F64) -> tuple[Any, Any]:
        """Cell indices (i, j) containing world points (scalars or arrays; may be out of bounds)."""
        j = np.floor((np.asarray(x) - self.origin[0]) / self.resolution).astype(np.int64)
        i = np.floor((np.asarray(y) - self.origin[1]) / self.resolution).astype(np.int64)
        return i, j

    def cell_center(self, i: Any, j: Any) -> tuple[Any, Any]:
        """World (x, y) of cell centres."""
        return (
            self.origin[0] + (np.asarray(j) + 0.5) * self.resolution,
            self.origin[1] + (np.asarray(i) + 0.5) * self.resolution,
        )

    def cells_in_rect(self, x0: float, y0: float, x1: float, y1: float) -> tuple[NDArray[np.int64], ...]:
        """Indices (ii, jj) of the cells whose centres lie in the rectangle."""
        H, W = self.shape
        xs, ys = self.cell_center(np.arange(H), np.arange(W))[::-1]
        jj = np.nonzero(
            (self.origin[0] + (np.arange(W) + 0.5) * self.resolution >= x0)
            & (self.origin[0] + (np.arange(W) + 0.5) * self.resolution <= x1)
        )[0]
        ii = np.nonzero(
            (self.origin[1] + (np.arange(H) + 0.5) * self.resolution >= y0)
            & (self.origin[1] + (np.arange(H) + 0.5) * self.resolution <= y1)
        )[0]
        gi, gj = np.meshgrid(ii, jj, indexing="ij")
        del xs, ys
        return gi.ravel(), gj.ravel()

    def near(self, points: F64, radius: float) -> NDArray[np.bool_]:
        """Grid-shaped mask of the cells whose centres lie within ``radius`` (m) of any of ``points`` ((K, >= 2)
        world x, y first; K = 0: no cell)."""
        from scipy.spatial import cKDTree

        pts = np.asarray(points, dtype=np.float64)
        H, W = self.shape
        if pts.size == 0:
            return np.zeros((H, W), dtype=bool)
        pts = pts.reshape(len(pts), -1)
        ii, jj = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
        cx, cy = self.cell_center(ii.ravel(), jj.ravel())
        d, _ = cKDTree(pts[:, :2]).query(np.column_stack([cx, cy]), distance_upper_bound=radius)
        return np.asarray(np.isfinite(d) & (d <= radius)).reshape(H, W)

    def is_free(self, x: float, y: float) -> bool:
        """Whether the robot's centre may be at (x, y)."""
        return bool(self.is_free_many(np.array([[x, y]]))[0])

    def is_free_many(self, xy: NDArray[Any]) -> NDArray[np.bool_]:
        """Vectorised :meth:`is_free` for (N, 2) points."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        i, j = self.world_to_cell(xy[:, 0], xy[:, 1])
        H, W = self.shape
        ok = (i >= 0) & (i < H) & (j >= 0) & (j < W)
        out = np.zeros(len(xy), dtype=bool)
        out[ok] = self.free[i[ok], j[ok]]
        return out

    def _segment_points(self, a_xy: Any, b_xy: Any) -> F64:
        """(N, 2) points along the segment a-b, a quarter cell apart, both ends included."""
        a, b = np.asarray(a_xy, dtype=np.float64), np.asarray(b_xy, dtype=np.float64)
        n = int(np.ceil(np.linalg.norm(b - a) / (0.25 * self.resolution))) + 1
        return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)

    def segment_free(self, a_xy: tuple[float, float], b_xy: tuple[float, float]) -> bool:
        """Whether the straight segment a-b stays in free space (sampled at a quarter cell)."""
        return bool(self.is_free_many(self._segment_points(a_xy, b_xy)).all())

    def clearance_many(self, xy: NDArray[Any]) -> F64:
        """Clearance (m) of the cells holding (N, 2) points: the distance from the cell centre to the nearest
        obstacle cell centre; 0 outside the grid and on cells that are not free."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        i, j = self.world_to_cell(xy[:, 0], xy[:, 1])
        H, W = self.shape
        ok = (i >= 0) & (i < H) & (j >= 0) & (j < W)
        out = np.zeros(len(xy), dtype=np.float64)
        out[ok] = np.where(self.free[i[ok], j[ok]], self.clearance[i[ok], j[ok]], 0.0)
        return out

    def margin_cost(self, margin: float, weight: float = 2.0) -> F32:
        """(H, W) Dijkstra cost multiplier that keeps paths ``margin`` (m) beyond the robot radius from obstacles
        where there is room: the A* planner's proximity term (:func:`pipeline.nav.astar.proximity_cost`) of each
        cell's clearance beyond what a free cell needs."""
        from pipeline.nav.astar import proximity_cost

        excess = np.minimum(self.clearance, 1e30) - 0.5 * self.resolution - self.robot_radius
        return proximity_cost(excess, margin, weight).astype(np.float32)

    def label_at(self, x: float, y: float) -> int:
        """Component label of the cell at (x, y) (0 when not free or outside)."""
        i, j = self.world_to_cell(x, y)
        H, W = self.shape
        if not (0 <= i < H and 0 <= j < W):
            return 0
        return int(self.labels[i, j])

    # ------------------------------------------------------------------ paths
    def _sources(self, a_xy: tuple[float, float]) -> tuple[NDArray[np.int64], F64]:
        i, j = self.world_to_cell(a_xy[0], a_xy[1])
        H, W = self.shape
        idx, d = [], []
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                ii, jj = int(i) + di, int(j) + dj
                if 0 <= ii < H and 0 <= jj < W and self.free[ii, jj]:
                    cx, cy = self.cell_center(ii, jj)
                    if di == 0 and dj == 0 or self.segment_free(a_xy, (float(cx), float(cy))):
                        idx.append(ii * W + jj)
                        d.append(math.hypot(float(cx) - a_xy[0], float(cy) - a_xy[1]))
        return np.asarray(idx, dtype=np.int64), np.asarray(d, dtype=np.float64)

    def distance_field(self, a_xy: tuple[float, float]) -> F64:
        """Geodesic distance (m) from ``a_xy`` to every cell centre ((H, W) float64, inf where unreachable).

        The last 8 fields are cached.
        """
        key = (float(a_xy[0]), float(a_xy[1]))
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        if not self.is_free(*key):
            field_ = np.full(self.shape, np.inf)
        else:
            src, d0 = self._sources(key)
            field_, _ = dijkstra(self.free, src, d0, self.resolution)
        self._cache[key] = field_
        while len(self._cache) > 8:
            self._cache.popitem(last=False)
        return field_

    def geodesic(self, a_xy: tuple[float, float], b_xy: tuple[float, float]) -> float:
        """Shortest traversable path length (m) between two points; inf if either is not free or unreachable.

        Straight, collision-free segments give the exact Euclidean distance; otherwise a 16-connected grid
        Dijkstra path shortened by line-of-sight string pulling (about 1 % of the any-angle optimum on the
        inflated grid). Always >= the Euclidean distance.
        """
        a = (float(a_xy[0]), float(a_xy[1]))
        b = (float(b_xy[0]), float(b_xy[1]))
        if not (self.is_free(*a) and self.is_free(*b)) or self.label_at(*a) != self.label_at(*b):
            return math.inf
        euclid = math.hypot(b[0] - a[0], b[1] - a[1])
        if self.segment_free(a, b):
            return euclid
        path = self.shortest_path(a, b, smooth=True)
        if len(path) < 2:
            return math.inf
        return max(float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()), euclid)

    def _string_pull(self, path: F64, margin: float = 0.0) -> F64:
        """Shorten a grid path greedily with line-of-sight checks (any-angle path, still collision-free).

        With ``margin`` > 0 a shortcut must also keep ``margin`` beyond the clearance a free cell needs, or, where
        the cell path itself comes closer over the stretch it replaces, as much as the cell path keeps there: the
        shortened path never grazes an obstacle that the cell path gave room.
        """
        if len(path) <= 2:
            return path
        keep = self.clearance_many(path) if margin > 0 else None
        need = 0.5 * self.resolution + self.robot_radius + margin
        out = [path[0]]
        anchor = 0
        k = anchor + 1
        while k < len(path) - 1:
            if keep is None:
                ok = self.segment_free(tuple(path[anchor]), tuple(path[k + 1]))
            else:  # the floor is > 0 and clearance_many is 0 off free cells, so this is also segment_free
                floor = min(need, float(keep[anchor:k + 2].min())) - 1e-9
                ok = bool(self.clearance_many(self._segment_points(path[anchor], path[k + 1])).min() >= floor)
            if ok:
                k += 1
                continue
            out.append(path[k])
            anchor = k
            k = anchor + 1
        out.append(path[-1])
        return np.asarray(out, dtype=np.float64)

    def reachable(self, a_xy: tuple[float, float], b_xy: tuple[float, float]) -> bool:
        """Whether both points are free and in the same connected component."""
        la = self.label_at(float(a_xy[0]), float(a_xy[1]))
        return la > 0 and la == self.label_at(float(b_xy[0]), float(b_xy[1]))

    def shortest_path(
        self,
        a_xy: tuple[float, float],
        b_xy: tuple[float, float],
        cost: F32 | None = None,
        smooth: bool = False,
        margin: float = 0.0,
    ) -> F64:
        """Polyline from a to b through free space; empty (0, 2) if unreachable.

        Args:
            a_xy, b_xy: endpoints.
            cost: optional (H, W) per-cell cost multiplier (>= 1), e.g. to keep away from walls.
            smooth: shorten the cell path by line-of-sight string pulling (any-angle, fewer vertices).
            margin: clearance (m) beyond the robot radius to keep where there is room (0: the shortest path,
                which grazes the inflated obstacles at corners): without ``cost``, the cell path's cost is
                :meth:`margin_cost`, and the string pulling keeps the margin (see :meth:`_string_pull`).

        Returns:
            (N, 2) world xy, a and b included (cell centres in between unless smoothed).
        """
        if not self.reachable(a_xy, b_xy):
            return np.zeros((0, 2))
        if not margin >= 0:
            raise ConfigError(f"margin must be >= 0, got {margin}")
        if margin > 0 and cost is None:
            cost = self.margin_cost(margin)
        src, d0 = self._sources((float(a_xy[0]), float(a_xy[1])))
        bi, bj = self.world_to_cell(b_xy[0], b_xy[1])
        target = int(bi) * self.shape[1] + int(bj)
        _, pred = dijkstra(self.free, src, d0, self.resolution, cost=cost, target=target)
        cells = backtrack(pred, target)
        if len(cells) == 0:
            return np.zeros((0, 2))
        cx, cy = self.cell_center(cells // self.shape[1], cells % self.shape[1])
        path = np.concatenate([[a_xy], np.stack([cx, cy], axis=1), [b_xy]]).astype(np.float64)
        return self._string_pull(path, margin) if smooth else path

    # ------------------------------------------------------------------ sampling / export
    def sample_free(
        self,
        rng: np.random.Generator,
        n: int | None = None,
        largest_component: bool = True,
        min_clearance: float = 0.0,
        within: NDArray[np.bool_] | None = None,
    ) -> F64:
        """Uniformly random free positions (cell chosen uniformly, jittered inside it).

        Args:
            rng: seeded generator.
            n: number of points (None: one point, returned as shape (2,)).
            largest_component: restrict to the largest connected component.
            min_clearance: extra minimum clearance (m) beyond the robot radius.
            within: grid-shaped mask the cells must also lie in (None: every cell).

        Returns:
            (2,) or (n, 2) float64 world xy.

        Raises:
            NoFreeSpaceError: no cell satisfies the constraints.
        """
        mask = self.free & (self.clearance - 0.5 * self.resolution >= self.robot_radius + min_clearance)
        if within is not None:
            mask &= within
        if largest_component and self.labels.max() > 0:
            counts = np.bincount(self.labels[mask].ravel(), minlength=int(self.labels.max()) + 1)
            counts[0] = 0
            mask &= self.labels == int(np.argmax(counts))
        ii, jj = np.nonzero(mask)
        if len(ii) == 0:
            raise NoFreeSpaceError("occupancy grid has no free cell matching the sampling constraints")
        m = 1 if n is None else int(n)
        k = rng.integers(0, len(ii), size=m)
        cx, cy = self.cell_center(ii[k], jj[k])
        j = rng.uniform(-0.45, 0.45, size=(m, 2)) * self.resolution
        pts = np.stack([cx, cy], axis=1) + j
        return pts[0] if n is None else pts

    def largest_component_mask(self) -> NDArray[np.bool_]:
        """(H, W) bool mask of the largest free component."""
        if self.labels.max() == 0:
            return np.zeros(self.shape, dtype=bool)
        counts = np.bincount(self.labels.ravel())
        counts[0] = 0
        return self.labels == int(np.argmax(counts))

    def layers(self) -> dict[str, NDArray[Any]]:
        """Arrays for a Foxglove Grid (row = y from ``origin``, column = x, cell = ``resolution``).

        Returns:
            ``{"occupancy": uint8 (H, W) 0 free / 50 inflated / 100 obstacle, "clearance": float32 (H, W)}``.
        """
        occ = np.where(self.obstacle, 100, np.where(self.free, 0, 50)).astype(np.uint8)
        return {"occupancy": occ, "clearance": self.clearance.astype(np.float32)}

    def free_area_m2(self) -> float:
        """Area (m^2) of the free cells."""
        return float(self.free.sum()) * self.resolution**2
