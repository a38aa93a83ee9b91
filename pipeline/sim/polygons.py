"""Small 2D polygon helpers (even-odd point-in-polygon, rasterisation onto a grid)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray


def points_in_polygon(xy: NDArray[Any], poly: NDArray[Any]) -> NDArray[np.bool_]:
    """Even-odd rule point-in-polygon.

    Args:
        xy: (N, 2) points.
        poly: (M, 2) polygon vertices (implicitly closed).

    Returns:
        (N,) bool, True inside.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    P = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
    x, y = xy[:, 0][:, None], xy[:, 1][:, None]
    x0, y0 = P[:, 0][None, :], P[:, 1][None, :]
    x1, y1 = np.roll(P[:, 0], -1)[None, :], np.roll(P[:, 1], -1)[None, :]
    cond = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    crossings = cond & (x < xc)
    return (crossings.sum(axis=1) % 2) == 1


def rasterize_polygons(
    polys: list[NDArray[Any]], shape: tuple[int, int], origin: tuple[float, float], resolution: float
) -> NDArray[np.bool_]:
    """(H, W) mask of the grid cells whose centres lie in any polygon (row = y, column = x)."""
    H, W = shape
    mask = np.zeros(shape, dtype=bool)
    if not polys:
        return mask
    gx, gy = np.meshgrid(
        origin[0] + (np.arange(W) + 0.5) * resolution, origin[1] + (np.arange(H) + 0.5) * resolution
    )
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    for p in polys:
        p = np.asarray(p, dtype=np.float64)
        lo, hi = p.min(axis=0), p.max(axis=0)
        sel = (pts[:, 0] >= lo[0]) & (pts[:, 0] <= hi[0]) & (pts[:, 1] >= lo[1]) & (pts[:, 1] <= hi[1])
        idx = np.nonzero(sel)[0]
        if len(idx):
            inside = points_in_polygon(pts[idx], p)
            mask.ravel()[idx[inside]] = True
    return mask
