"""Occupancy grid: slicing over the height band, inflation, geodesic distance, reachability, sampling."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.sim.meshbuild import MeshBuilder
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.scenes import build_scene
from tests.conftest import clearance_excess_along
from tests.sim.conftest import EMPTY_ROOM, write_toml


@pytest.fixture(scope="module")
def empty_grid(tmp_path_factory: pytest.TempPathFactory) -> OccupancyGrid:
    d: Path = tmp_path_factory.mktemp("defs")
    write_toml(d, "empty", EMPTY_ROOM)
    return OccupancyGrid.from_scene(build_scene("empty", definitions_dir=d), robot_radius=0.18)


def test_geodesic_equals_euclidean_in_an_empty_room(empty_grid: OccupancyGrid) -> None:
    rng = np.random.default_rng(0)
    pts = empty_grid.sample_free(rng, n=40)
    for a, b in zip(pts[:20], pts[20:], strict=True):
        g = empty_grid.geodesic(tuple(a), tuple(b))
        assert g == pytest.approx(math.dist(a, b), abs=1e-9)
    # The grid Dijkstra itself (used around obstacles) is accurate to a few percent in open space.
    a = (0.6, 0.6)
    field = empty_grid.distance_field(a)
    ii, jj = np.nonzero(np.isfinite(field))
    cx, cy = empty_grid.cell_center(ii, jj)
    euclid = np.hypot(cx - a[0], cy - a[1])
    far = euclid > 1.0
    rel = field[ii, jj][far] / euclid[far]
    assert rel.min() >= 1.0 - 1e-9 and rel.max() < 1.03


def test_geodesic_is_at_least_euclidean_and_detours_obstacles(tiny_grid: OccupancyGrid) -> None:
    rng = np.random.default_rng(1)
    pts = tiny_grid.sample_free(rng, n=60)
    detours = 0
    for a, b in zip(pts[:30], pts[30:], strict=True):
        g = tiny_grid.geodesic(tuple(a), tuple(b))
        e = math.dist(a, b)
        assert math.isfinite(g) and g >= e - 1e-9
        if not tiny_grid.segment_free(tuple(a), tuple(b)):
            assert g > e
            detours += 1
    assert tiny_grid.geodesic((pts[0][0], pts[0][1]), (50.0, 50.0)) == math.inf
    assert not tiny_grid.reachable(tuple(pts[0]), (-5.0, 1.0))
    assert tiny_grid.reachable(tuple(pts[0]), tuple(pts[1]))


def test_wall_detour_matches_analytic_length() -> None:
    # 6 x 4 m box room split by a wall at x = 3 with a 1 m gap at the top (y in [3, 4]).
    mb = MeshBuilder(0.5)
    mb.add_quad((0, 0, 0), (6, 0, 0), (0, 4, 0), "floor")
    for box in [
        (-0.1, -0.1, 0, 6.1, 0.0, 2),
        (-0.1, 4.0, 0, 6.1, 4.1, 2),
        (-0.1, 0, 0, 0.0, 4, 2),
        (6.0, 0, 0, 6.1, 4, 2),
        (2.95, 0.0, 0, 3.05, 3.0, 2),
    ]:
        mb.add_box(box, "wall")
    V, T = mb.geometry()
    g = OccupancyGrid.from_mesh(V, T, robot_radius=0.2, resolution=0.05)
    a, b = (1.5, 1.0), (4.5, 1.0)

    def around_wall_end(radius: float) -> float:
        # a -> tangent to the circle of ``radius`` around the wall end's corner (2.95, 3) -> arc over the
        # top -> 0.1 m across the end -> mirror image down to b.
        c = (2.95, 3.0)
        d = math.dist(a, c)
        phi = (math.atan2(a[1] - c[1], a[0] - c[0]) - math.acos(radius / d)) % (2 * math.pi)
        return 2 * (math.sqrt(d * d - radius * radius) + radius * (phi - math.pi / 2)) + 0.1

    geo = g.geodesic(a, b)
    # The grid is conservative by up to 1.5 cells (half-cell margin + outward rasterisation).
    assert around_wall_end(0.2) <= geo <= 1.01 * around_wall_end(0.2 + 1.5 * 0.05)
    path = g.shortest_path(a, b)
    assert g.is_free_many(path).all() and path[:, 1].max() > 3.0


def test_height_band_decides_what_blocks() -> None:
    mb = MeshBuilder(0.5)
    mb.add_quad((0, 0, 0), (4, 0, 0), (0, 4, 0), "floor")
    mb.add_box((0.5, 0.5, 0.0, 1.0, 1.0, 0.3), "furniture")  # low crate: blocks
    mb.add_box((2.5, 2.5, 1.5, 3.5, 3.5, 1.8), "furniture", bottom=True)  # above the band: does not block
    V, T = mb.geometry()
    g = OccupancyGrid.from_mesh(V, T, robot_radius=0.1, resolution=0.05, z_band=(0.05, 1.0))
    assert not g.is_free(0.75, 0.75)  # inside the crate
    assert not g.is_free(0.45, 0.75)  # within the radius of its side
    assert g.is_free(3.0, 3.0) and g.is_free(2.0, 2.0)
    assert not g.is_free(-1.0, 2.0)  # no floor outside
    layers = g.layers()
    assert layers["occupancy"].shape == g.shape and layers["occupancy"].dtype == np.uint8


def test_sample_free_is_seeded_and_free(tiny_grid: OccupancyGrid) -> None:
    a = tiny_grid.sample_free(np.random.default_rng(3), n=50)
    b = tiny_grid.sample_free(np.random.default_rng(3), n=50)
    assert np.array_equal(a, b)
    assert tiny_grid.is_free_many(a).all()


def test_a_path_margin_keeps_clear_of_a_corner_and_still_passes_a_narrow_door() -> None:
    res, r = 0.05, 0.18
    obstacle = np.zeros((100, 100), dtype=bool)  # 5 m x 5 m
    obstacle[[0, -1], :] = obstacle[:, [0, -1]] = True
    obstacle[40:60, 40:60] = True  # a 1 m pillar between start and goal
    grid = OccupancyGrid.from_obstacles(obstacle, (0.0, 0.0), res, r)
    a, b = (1.0, 1.2), (4.0, 3.8)
    plain = grid.shortest_path(a, b, smooth=True)
    kept = grid.shortest_path(a, b, smooth=True, margin=0.3)
    excess = clearance_excess_along
    assert excess(grid, plain).min() < 0.05, "the shortest path grazes the pillar's inflated corner"
    assert excess(grid, kept).min() >= 0.3 - 2 * res, "the margin path keeps its margin where there is room"
    assert np.allclose(kept[[0, -1]], [a, b]) and grid.is_free_many(kept).all()
    length = lambda p: float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())  # noqa: E731
    assert length(plain) < length(kept) < 1.2 * length(plain)
    # in open space the margin changes nothing
    assert np.allclose(grid.shortest_path((0.5, 0.5), (1.5, 3.0), smooth=True, margin=0.3),
                       grid.shortest_path((0.5, 0.5), (1.5, 3.0), smooth=True))
    # a door narrower than robot + margin on both sides: the path still goes through it, as wide as the door allows
    walled = np.zeros((100, 100), dtype=bool)
    walled[[0, -1], :] = walled[:, [0, -1]] = True
    walled[48:52, :] = True
    walled[48:52, 40:50] = False  # a 0.5 m door
    door = OccupancyGrid.from_obstacles(walled, (0.0, 0.0), res, r)
    through = door.shortest_path((1.0, 1.0), (4.0, 4.0), smooth=True, margin=0.3)
    assert len(through) >= 2 and door.is_free_many(through).all()
    assert excess(door, through).min() >= -1e-6
    with pytest.raises(Exception, match="margin"):
        grid.shortest_path(a, b, margin=-0.1)
