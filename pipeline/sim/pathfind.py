"""Grid shortest paths: 16-connected Dijkstra (numba), max angular error about 2.7 % vs. Euclidean."""

from __future__ import annotations

import heapq

import numba as nb
import numpy as np
from numpy.typing import NDArray

# 16-neighbourhood: (di, dj) steps; diagonal and knight moves check the cells they pass through.
_MOVES = np.array(
    [
        (0, 1),
        (1, 0),
        (0, -1),
        (-1, 0),
        (1, 1),
        (1, -1),
        (-1, 1),
        (-1, -1),
        (1, 2),
        (2, 1),
        (-1, 2),
        (-2, 1),
        (1, -2),
        (2, -1),
        (-1, -2),
        (-2, -1),
    ],
    dtype=np.int64,
)


@nb.njit(cache=True)
def _dijkstra(
    free: NDArray[np.bool_],
    cost: NDArray[np.float32],
    src_idx: NDArray[np.int64],
    src_d: NDArray[np.float64],
    target: int,
    res: float,
    moves: NDArray[np.int64],
    max_dist: float,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    H, W = free.shape
    n = H * W
    dist = np.full(n, np.inf)
    pred = np.full(n, -1, dtype=np.int64)
    heap = [(0.0, np.int64(-1))]
    heapq.heappop(heap)
    for k in range(src_idx.shape[0]):
        s = src_idx[k]
        if src_d[k] < dist[s]:
            dist[s] = src_d[k]
            heapq.heappush(heap, (src_d[k], s))
    while len(heap) > 0:
        d, u = heapq.heappop(heap)
        if d > dist[u]:
            continue
        if u == target or d > max_dist:
            break
        ui, uj = u // W, u % W
        for m in range(moves.shape[0]):
            di, dj = moves[m, 0], moves[m, 1]
            vi, vj = ui + di, uj + dj
            if vi < 0 or vj < 0 or vi >= H or vj >= W or not free[vi, vj]:
                continue
            adi, adj = abs(di), abs(dj)
            if adi + adj == 2:
                if not (free[ui + di, uj] and free[ui, uj + dj]):
                    continue
            elif adi + adj == 3:
                if adi == 2:
                    ok = free[ui + di // 2, uj] and free[ui + di // 2, uj + dj]
                else:
                    ok = free[ui, uj + dj // 2] and free[ui + di, uj + dj // 2]
                if not ok:
                    continue
            step = res * np.sqrt(float(di * di + dj * dj)) * 0.5 * (cost[ui, uj] + cost[vi, vj])
            v = vi * W + vj
            nd = d + step
            if nd < dist[v]:
                dist[v] = nd
                pred[v] = u
                heapq.heappush(heap, (nd, v))
    return dist.reshape(H, W), pred


def dijkstra(
    free: NDArray[np.bool_],
    src_idx: NDArray[np.int64],
    src_d: NDArray[np.float64],
    res: float,
    cost: NDArray[np.float32] | None = None,
    target: int = -1,
    max_dist: float = np.inf,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Multi-source Dijkstra on a boolean grid.

    Args:
        free: (H, W) traversable cells.
        src_idx: (S,) flat source cell indices.
        src_d: (S,) initial distances of the sources (m).
        res: cell size (m).
        cost: (H, W) float32 per-cell cost multiplier (>= 1), default 1 (pure metric length).
        target: flat index at which to stop early (-1: full field).
        max_dist: stop expanding beyond this distance.

    Returns:
        (dist (H, W) float64 with inf where unreached, pred (H*W,) int64 predecessor flat index or -1).
    """
    c = (
        np.ones(free.shape, dtype=np.float32)
        if cost is None
        else np.ascontiguousarray(cost, dtype=np.float32)
    )
    return _dijkstra(
        np.ascontiguousarray(free),
        c,
        np.ascontiguousarray(src_idx, dtype=np.int64),
        np.ascontiguousarray(src_d, dtype=np.float64),
        int(target),
        float(res),
        _MOVES,
        float(max_dist),
    )


def backtrack(pred: NDArray[np.int64], target: int) -> NDArray[np.int64]:
    """Flat cell indices from a source to ``target`` following ``pred`` (empty if unreached)."""
    out = []
    u = int(target)
    guard = pred.shape[0] + 1
    while u >= 0 and guard > 0:
        out.append(u)
        u = int(pred[u])
        guard -= 1
    return np.asarray(out[::-1], dtype=np.int64)
