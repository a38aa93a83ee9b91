"""2D clearance / occupancy map of a splat over the robot's height band.

Cells of a regular (x, y) grid are marked as *obstacle* when the vertical column of the cell inside the band
``z_min <= z <= z_max`` touches a collision ellipsoid (tested exactly with the ellipsoid distance at sample
points
spaced ``resolution`` / ``z_step`` apart, with the half cell diagonal as sphere radius, so thin obstacles are
never
missed). Only ellipsoids intersecting the band are considered, which removes the floor. The clearance of every
other cell is the Euclidean distance transform to the nearest obstacle cell minus one cell diagonal, which
makes it a
*lower bound* of the true (3D) distance from any point of the cell's column to any obstacle inside the band.
A cell
is occupied when its clearance is ``<= robot_radius`` (inflation by the robot radius).

Units are those of the :class:`~pipeline.nav.ellipsoid.EllipsoidSet` (world metres when it was built with the
``world_from_splat`` similarity; splat units otherwise).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import distance_transform_edt

from pipeline.nav.ellipsoid import EllipsoidSet
from pipeline.nav.errors import NavInputError

F64 = NDArray[np.float64]
BoolA = NDArray[np.bool_]


@dataclass(frozen=True)
class GridSpec:
    """A regular 2D grid; cell ``(iy, ix)`` has centre ``(x_min + (ix + 0.5) res, y_min + (iy + 0.5) res)``.

    Attributes:
        x_min, y_min: lower-left corner of the grid.
        resolution: cell size (> 0).
        nx, ny: number of cells along x and y (>= 1).
    """

    x_min: float
    y_min: float
    resolution: float
    nx: int
    ny: int

    def __post_init__(self) -> None:
        if not (self.resolution > 0 and math.isfinite(self.resolution)):
            raise NavInputError(f"resolution must be finite and > 0, got {self.resolution}")
        if self.nx < 1 or self.ny < 1:
            raise NavInputError(f"grid size nx, ny must be >= 1, got ({self.nx}, {self.ny})")

    @classmethod
    def from_bounds(
        cls, x_min: float, y_min: float, x_max: float, y_max: float, resolution: float
    ) -> GridSpec:
        """Smallest grid of cell size ``resolution`` covering the rectangle.

        Raises:
            NavInputError: if the bounds are empty or not finite.
        """
        if (
            not all(math.isfinite(v) for v in (x_min, y_min, x_max, y_max))
            or x_max <= x_min
            or y_max <= y_min
        ):
            raise NavInputError(
                f"bounds: need x_min < x_max, y_min < y_max, got ({x_min}, {y_min}, {x_max}, {y_max})"
            )
        if not resolution > 0:
            raise NavInputError(f"resolution must be > 0, got {resolution}")
        nx = max(1, math.ceil((x_max - x_min) / resolution - 1e-9))
        ny = max(1, math.ceil((y_max - y_min) / resolution - 1e-9))
        return cls(float(x_min), float(y_min), float(resolution), int(nx), int(ny))

    def centers(self) -> tuple[F64, F64]:
        """Cell-centre coordinates: ``xs`` (nx,) and ``ys`` (ny,)."""
        xs = self.x_min + (np.arange(self.nx, dtype=np.float64) + 0.5) * self.resolution
        ys = self.y_min + (np.arange(self.ny, dtype=np.float64) + 0.5) * self.resolution
        return xs.astype(np.float64), ys.astype(np.float64)

    def world_to_cell(self, x: float, y: float) -> tuple[int, int]:
        """``(iy, ix)`` of the cell containing ``(x, y)`` (may be outside the grid)."""
        return (
            int(math.floor((y - self.y_min) / self.resolution)),
            int(math.floor((x - self.x_min) / self.resolution)),
        )

    def cell_to_world(self, iy: int, ix: int) -> tuple[float, float]:
        """Centre ``(x, y)`` of cell ``(iy, ix)``."""
        return (self.x_min + (ix + 0.5) * self.resolution, self.y_min + (iy + 0.5) * self.resolution)

    def contains(self, iy: int, ix: int) -> bool:
        """Whether ``(iy, ix)`` is a valid cell."""
        return 0 <= iy < self.ny and 0 <= ix < self.nx


@dataclass(frozen=True)
class ClearanceConfig:
    """Height band and inflation of the clearance map (units of the ellipsoid set).

    Attributes:
        z_min, z_max: the robot's height band (floor at z = 0; start z_min above the floor's Gaussians).
        robot_radius: inflation radius; cells with clearance <= robot_radius are occupied.
        z_step: vertical spacing of the column samples (default: the grid resolution).
    """

    z_min: float
    z_max: float
    robot_radius: float
    z_step: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.z_min) and math.isfinite(self.z_max) and self.z_max >= self.z_min):
            raise NavInputError(f"height band: need finite z_min <= z_max, got ({self.z_min}, {self.z_max})")
        if not (self.robot_radius >= 0 and math.isfinite(self.robot_radius)):
            raise NavInputError(f"robot_radius must be finite and >= 0, got {self.robot_radius}")
        if self.z_step is not None and not self.z_step > 0:
            raise NavInputError(f"z_step must be > 0, got {self.z_step}")


@dataclass(frozen=True)
class ClearanceMap:
    """Result of :func:`build_clearance_map`; arrays are indexed ``[iy, ix]``.

    Attributes:
        grid: the grid.
        obstacle: (ny, nx) bool, the cell's column touches an ellipsoid in the band.
        clearance: (ny, nx) float64 lower bound of the distance to obstacles (0 on obstacle cells).
        occupied: (ny, nx) bool, ``clearance <= robot_radius``.
        robot_radius: the inflation radius used.
    """

    grid: GridSpec
    obstacle: BoolA
    clearance: F64
    occupied: BoolA
    robot_radius: float


def build_clearance_map(ellipsoids: EllipsoidSet, grid: GridSpec, cfg: ClearanceConfig) -> ClearanceMap:
    """Occupancy and clearance of the robot's height band on a 2D grid.

    Args:
        ellipsoids: collision ellipsoids (world frame, z up).
        grid: the planning grid.
        cfg: height band and robot radius.

    Returns:
        The clearance map (see :class:`ClearanceMap`).
    """
    band = ellipsoids.in_band(cfg.z_min, cfg.z_max)
    res = grid.resolution
    z_step = cfg.z_step or res
    nz = max(1, math.ceil((cfg.z_max - cfg.z_min) / z_step - 1e-9))
    zs = (
        cfg.z_min + (np.arange(nz) + 0.5) * (cfg.z_max - cfg.z_min) / nz
        if cfg.z_max > cfg.z_min
        else np.array([cfg.z_min])
    )
    dz = (cfg.z_max - cfg.z_min) / nz
    # Every point of the column segment is within this radius of one of the samples.
    probe = math.sqrt(0.5 * res * res + 0.25 * dz * dz)
    xs, ys = grid.centers()
    obstacle = np.zeros((grid.ny, grid.nx), dtype=bool)
    if len(band):
        gx, gy = np.meshgrid(xs, ys)  # (ny, nx)
        flat_x, flat_y = gx.ravel(), gy.ravel()
        hit = np.zeros(flat_x.size, dtype=bool)
        for z in zs:
            todo = np.flatnonzero(~hit)
            if todo.size == 0:
                break
            pts = np.column_stack([flat_x[todo], flat_y[todo], np.full(todo.size, z)])
            hit[todo[band.sphere_collides(pts, probe)]] = True
        obstacle = hit.reshape(grid.ny, grid.nx)
    if obstacle.any():
        edt = distance_transform_edt(~obstacle) * res
        clearance = np.where(obstacle, 0.0, np.maximum(edt - math.sqrt(2.0) * res, 0.0))
    else:
        clearance = np.full((grid.ny, grid.nx), np.inf)
    occupied = clearance <= cfg.robot_radius
    return ClearanceMap(grid, obstacle, clearance, occupied, float(cfg.robot_radius))


def splat_clearance_map(model: Any, T_db: NDArray[np.float64], extra_xy: Sequence[tuple[float, float]],
                        resolution: float, margin: float, confidence_scale: float, opacity_min: float,
                        cfg: ClearanceConfig) -> ClearanceMap:
    """The clearance map of a splat (SAFER-Splat ellipsoids in the robot's height band, inflated by its radius)
    over the DB cameras' bounding box and ``extra_xy`` (e.g. the pose estimates), grown by ``margin``.

    Args:
        model: the splat (:class:`~pipeline.splat.model.GaussianModel`).
        T_db: (N, 4, 4) its training (DB) cameras ``T_splat_cam``.
        extra_xy: more points (splat frame) the grid must cover.
        resolution: cell size (m).
        margin: growth of the covered box (m).
        confidence_scale, opacity_min: how Gaussians become ellipsoids (:meth:`EllipsoidSet.from_splat`).
        cfg: the height band and robot radius.
    """
    from pipeline.geometry import matrix_to_pose2d

    xy = np.array([matrix_to_pose2d(T)[:2] for T in T_db])
    pts = np.concatenate([xy, np.asarray(extra_xy, dtype=np.float64).reshape(-1, 2)])
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    grid = GridSpec.from_bounds(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), resolution)
    return build_clearance_map(EllipsoidSet.from_splat(model, confidence_scale, opacity_min), grid, cfg)
