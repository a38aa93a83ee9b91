"""Image-pair selection for matching: sequential overlap plus odometry proximity.

Pure numpy/scipy; pycolmap only reads the resulting pair list.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from pipeline.geometry import wrap_angle

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


def sequential_pairs(num_images: int, overlap: int) -> I64:
    """Pairs ``(i, j)`` with ``0 < j - i <= overlap``.

    Args:
        num_images: N.
        overlap: sequential neighbours per image.

    Returns:
        (M, 2) int64, ``i < j``, lexicographically sorted.
    """
    out = [(i, j) for i in range(num_images) for j in range(i + 1, min(num_images, i + overlap + 1))]
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def odometry_pairs(
    odom: F64,
    overlap: int,
    radius_m: float,
    max_heading_deg: float,
    max_neighbors: int,
    lookahead_m: float = 1.0,
) -> I64:
    """Sequential pairs plus pairs of images taken from nearby odometry poses with similar headings.

    Two images are proximity candidates when their headings differ by at most ``max_heading_deg`` and either
    their positions or their look-at points (``lookahead_m`` ahead along the heading: cameras looking at the
    same wall from different distances) lie within ``radius_m``. Each image keeps its ``max_neighbors``
    nearest candidates (by the smaller of the two distances); the union over images is returned.

    Args:
        odom: (N, 3) odometry poses ``(x, y, yaw)`` (m, m, rad).
        overlap: sequential neighbours per image.
        radius_m: proximity radius (m).
        max_heading_deg: heading tolerance (deg).
        max_neighbors: proximity pairs kept per image.
        lookahead_m: look-at distance (m); 0 disables the look-at test.

    Returns:
        (M, 2) int64 unique pairs, ``i < j``, lexicographically sorted.

    Raises:
        ValueError: if ``odom`` is not (N, 3) finite.
    """
    odom = np.asarray(odom, dtype=np.float64)
    if odom.ndim != 2 or odom.shape[1] != 3 or not np.isfinite(odom).all():
        raise ValueError(f"odometry_pairs: odom must be finite (N, 3), got {odom.shape}")
    n = odom.shape[0]
    pairs: set[tuple[int, int]] = {(int(i), int(j)) for i, j in sequential_pairs(n, overlap)}
    pos = odom[:, :2]
    heading = np.stack([np.cos(odom[:, 2]), np.sin(odom[:, 2])], axis=1)
    look = pos + lookahead_m * heading
    max_h = math.radians(max_heading_deg)
    cand: dict[int, dict[int, float]] = {i: {} for i in range(n)}
    for pts in (pos, look) if lookahead_m > 0 else (pos,):
        tree = cKDTree(pts)
        for i, j in tree.query_pairs(radius_m, output_type="ndarray"):
            if abs(float(wrap_angle(float(odom[i, 2] - odom[j, 2])))) > max_h:
                continue
            d = float(np.linalg.norm(pts[i] - pts[j]))
            for a, b in ((int(i), int(j)), (int(j), int(i))):
                cand[a][b] = min(d, cand[a].get(b, math.inf))
    for i in range(n):
        near = sorted(cand[i].items(), key=lambda kv: (kv[1], kv[0]))[:max_neighbors]
        for j, _ in near:
            if j != i:
                pairs.add((min(i, j), max(i, j)))
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)
