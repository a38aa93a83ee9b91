"""The Gaussian budget of a map from its data: Gaussians per square metre of floor the SfM points cover.

A constant budget gives a 190 m² floor as many Gaussians as an 80 m² one, so a large floor's map is blurred
where a small one's is sharp, and every map has the same size on disk. The budget here scales with the
**mapped area**: the cells of a ``cell_m`` floor grid (world frame, z up) in which at least ``min_points`` SfM
points fall, walls and floor alike, i.e. the part of the floor plan the images saw well enough to triangulate.
It is measured from the SfM reconstruction alone, so a real log gets the same rule as a simulated floor.
The stage's knobs are ``splat.capacity.*`` (:class:`pipeline.stages.splat.CapacityConfig`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


def mapped_area_m2(xyz: NDArray[np.floating], cell_m: float = 0.5, min_points: int = 3) -> float:
    """Floor area covered by SfM points: cells of a ``cell_m`` grid in x, y holding ``>= min_points`` of them.

    Args:
        xyz: (N, 3) points in the metric world frame (z up); non-finite rows are ignored.
        cell_m: cell side (m).
        min_points: points per cell for it to count.

    Returns:
        The area in m² (0 for no points).
    """
    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        return 0.0
    ij = np.floor(p[:, :2] / cell_m).astype(np.int64)
    _, counts = np.unique(ij, axis=0, return_counts=True)
    return float(np.count_nonzero(counts >= min_points)) * cell_m * cell_m


def budget(area_m2: float, per_m2: float, min_cap: int, cap_max: int) -> int:
    """The Gaussian budget for a mapped area: ``min(max(ceil(per_m2 * area), min_cap), cap_max)``, and ``cap_max``
    when ``per_m2 <= 0`` (the rule off)."""
    if per_m2 <= 0:
        return int(cap_max)
    return int(min(max(math.ceil(per_m2 * area_m2), min_cap), cap_max))
