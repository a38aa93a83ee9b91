"""Seeded navigation episodes (start pose, goal pose) with a minimum geodesic distance."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.sim.errors import ConfigError, NoFreeSpaceError
from pipeline.sim.occupancy import OccupancyGrid


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode.

    Attributes:
        index: episode number.
        start: start pose (x, y, yaw).
        goal: goal pose (x, y, yaw).
        geodesic: shortest traversable path length start -> goal (m).
        euclidean: straight-line distance (m).
    """

    index: int
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    geodesic: float
    euclidean: float


def sample_episodes(
    grid: OccupancyGrid,
    trials: int,
    min_geodesic: float,
    seed: int,
    max_geodesic: float = math.inf,
    min_clearance: float = 0.1,
    max_tries_per_episode: int = 200,
    within: NDArray[np.bool_] | None = None,
) -> list[EpisodeSpec]:
    """Sample ``trials`` episodes uniformly over the reachable free space.

    Goals may lie anywhere reachable, including rooms the exploration did not enter (``no_explore``).

    Args:
        grid: traversability grid of the scene (inflated by the robot radius).
        trials: number of episodes.
        min_geodesic: minimum geodesic start-goal distance (m).
        seed: seed of the sampling (same seed -> same episodes).
        max_geodesic: maximum geodesic distance (m).
        min_clearance: extra clearance (m) beyond the robot radius for starts and goals.
        max_tries_per_episode: sampling attempts per episode before giving up.
        within: grid-shaped mask that starts and goals must both lie in (e.g. near the image DB's cameras,
            :meth:`OccupancyGrid.near`); None: anywhere reachable.

    Returns:
        The episodes, in order.

    Raises:
        ConfigError: invalid arguments.
        NoFreeSpaceError: no pair satisfying the distance constraints was found.
    """
    if trials < 0:
        raise ConfigError(f"trials must be >= 0, got {trials}")
    if min_geodesic < 0 or max_geodesic <= min_geodesic:
        raise ConfigError(f"need 0 <= min_geodesic < max_geodesic, got {min_geodesic}, {max_geodesic}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xE9]))
    out: list[EpisodeSpec] = []
    for k in range(trials):
        for _ in range(max_tries_per_episode):
            a = grid.sample_free(rng, min_clearance=min_clearance, within=within)
            field = grid.distance_field((float(a[0]), float(a[1])))
            ok = (
                np.isfinite(field)
                & (field >= min_geodesic)
                & (field <= max_geodesic)
                & grid.free
                & (grid.clearance - 0.5 * grid.resolution >= grid.robot_radius + min_clearance)
            )
            if within is not None:
                ok &= within
            cells = np.flatnonzero(ok.ravel())
            if len(cells) == 0:
                continue
            c = int(cells[rng.integers(len(cells))])
            bx, by = grid.cell_center(c // grid.shape[1], c % grid.shape[1])
            b = (float(bx), float(by))
            geo = grid.geodesic((float(a[0]), float(a[1])), b)
            if not (min_geodesic <= geo <= max_geodesic):
                continue
            yaw_s, yaw_g = rng.uniform(-math.pi, math.pi, size=2)
            out.append(
                EpisodeSpec(
                    k,
                    (float(a[0]), float(a[1]), float(yaw_s)),
                    (b[0], b[1], float(yaw_g)),
                    geo,
                    math.hypot(b[0] - float(a[0]), b[1] - float(a[1])),
                )
            )
            break
        else:
            raise NoFreeSpaceError(
                f"episode {k}: no start/goal pair with geodesic in [{min_geodesic}, "
                f"{max_geodesic}] m after {max_tries_per_episode} tries"
            )
    return out
