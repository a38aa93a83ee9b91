"""Episodes: seeded, minimum geodesic distance, goals anywhere reachable (incl. no_explore rooms)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.sim.episodes import sample_episodes
from pipeline.sim.errors import ConfigError, NoFreeSpaceError
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.polygons import points_in_polygon
from pipeline.sim.scenes import build_scene


@pytest.fixture(scope="module")
def medium() -> tuple[OccupancyGrid, np.ndarray]:
    scene = build_scene("medium")
    return OccupancyGrid.from_scene(scene, 0.18), np.asarray(scene.metadata()["no_explore"][0]["polygon"])


def test_episodes_respect_min_geodesic_and_are_seeded(medium: tuple[OccupancyGrid, np.ndarray]) -> None:
    grid, store = medium
    eps = sample_episodes(grid, trials=30, min_geodesic=3.0, seed=7)
    assert len(eps) == 30 and [e.index for e in eps] == list(range(30))
    for e in eps:
        assert e.geodesic >= 3.0 and e.geodesic >= e.euclidean - 1e-9
        assert grid.is_free(*e.start[:2]) and grid.is_free(*e.goal[:2])
        assert grid.reachable(e.start[:2], e.goal[:2])
        assert e.euclidean == pytest.approx(math.dist(e.start[:2], e.goal[:2]))
        assert -math.pi <= e.goal[2] <= math.pi
    assert sample_episodes(grid, trials=30, min_geodesic=3.0, seed=7) == eps
    assert sample_episodes(grid, trials=30, min_geodesic=3.0, seed=8) != eps
    goals = np.array([e.goal[:2] for e in eps])
    assert points_in_polygon(goals, store).any()  # the seen-but-not-visited room can hold goals


def test_episodes_within_a_region(medium: tuple[OccupancyGrid, np.ndarray]) -> None:
    """within: starts and goals only in the mask (here: within 1.5 m of three points); None keeps the old draws."""
    grid, _ = medium
    anchors = np.array([[2.0, 2.0], [5.0, 2.5], [6.5, 5.0]])
    region = grid.near(anchors, 1.5)
    assert region.shape == grid.shape and 0 < region.sum() < region.size
    eps = sample_episodes(grid, trials=12, min_geodesic=1.0, seed=3, within=region)
    half_cell = grid.resolution / math.sqrt(2)
    for e in eps:
        for p in (e.start, e.goal):
            assert np.min(np.hypot(*(anchors - np.array(p[:2])).T)) <= 1.5 + half_cell
    assert sample_episodes(grid, trials=5, min_geodesic=3.0, seed=7, within=None) == \
        sample_episodes(grid, trials=5, min_geodesic=3.0, seed=7)
    assert not grid.near(np.zeros((0, 3)), 1.0).any()


def test_episode_errors(medium: tuple[OccupancyGrid, np.ndarray]) -> None:
    grid, _ = medium
    with pytest.raises(ConfigError):
        sample_episodes(grid, trials=-1, min_geodesic=1.0, seed=0)
    with pytest.raises(NoFreeSpaceError, match="geodesic"):
        sample_episodes(
            grid, trials=1, min_geodesic=500.0, max_geodesic=600.0, seed=0, max_tries_per_episode=3
        )
