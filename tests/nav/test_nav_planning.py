"""Clearance map and collision-/loss-aware A* on walls made of Gaussians."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.nav.astar import PlannerConfig, plan_path, resample_path
from pipeline.nav.clearance import ClearanceConfig, GridSpec, build_clearance_map
from pipeline.nav.ellipsoid import EllipsoidSet
from pipeline.nav.errors import BlockedEndpointError, NoPathError

BAND = ClearanceConfig(z_min=0.15, z_max=1.0, robot_radius=0.2)
GRID = GridSpec.from_bounds(-3.0, -3.0, 3.0, 3.0, 0.1)


def _wall(
    y0: float, y1: float, x: float = 0.0, step: float = 0.1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gaussians of sigma 0.06 filling the plane x = x between y0 and y1, z 0.1 .. 1.2."""
    ys, zs = np.meshgrid(np.arange(y0, y1 + 1e-9, step), np.arange(0.1, 1.21, step))
    means = np.column_stack([np.full(ys.size, x), ys.ravel(), zs.ravel()])
    return means, np.tile([1.0, 0, 0, 0], (ys.size, 1)), np.full((ys.size, 3), 0.06)


def _floor() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xs, ys = np.meshgrid(np.arange(-3, 3.01, 0.3), np.arange(-3, 3.01, 0.3))
    means = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
    return means, np.tile([1.0, 0, 0, 0], (xs.size, 1)), np.tile([0.2, 0.2, 0.01], (xs.size, 1))


def _scene(*parts: tuple[np.ndarray, np.ndarray, np.ndarray]) -> EllipsoidSet:
    return EllipsoidSet.from_gaussians(*(np.concatenate(p) for p in zip(*parts, strict=True)))


def _dense_polyline(poses: np.ndarray, step: float = 0.02) -> np.ndarray:
    pts = [poses[0, :2]]
    for a, b in zip(poses[:-1, :2], poses[1:, :2], strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        pts.extend(a + (b - a) * t for t in np.linspace(0, 1, n + 1)[1:])
    return np.array(pts)


def test_floor_is_ignored_and_free_path_is_straight() -> None:
    cmap = build_clearance_map(_scene(_floor()), GRID, BAND)
    assert not cmap.obstacle.any() and not cmap.occupied.any()
    plan = plan_path(cmap, (-1.95, 0.05), (1.95, 0.05))  # cell centres: the grid path is the straight line
    assert plan.length == pytest.approx(3.9, abs=1e-9)
    np.testing.assert_allclose(plan.poses[:, 1], 0.05, atol=1e-12)
    np.testing.assert_allclose(plan.poses[:, 2], 0.0, atol=1e-12)


def test_routes_around_a_wall_collision_free() -> None:
    ell = _scene(_wall(-3.0, 1.5), _floor())
    cmap = build_clearance_map(ell, GRID, BAND)
    start, goal = (-2.0, 0.0, 0.3), (2.0, 0.0, -1.0)
    plan = plan_path(cmap, start, goal, PlannerConfig(spacing=0.25))
    # must pass beyond the wall's end at y = 1.5 (+ sigma + robot radius)
    assert plan.length > 2 * np.hypot(2.0, 1.5 + 0.06 + 0.2)
    assert plan.poses[:, 1].max() > 1.5 + 0.06 + 0.2
    np.testing.assert_allclose(plan.poses[0, :2], start[:2])
    np.testing.assert_allclose(plan.poses[-1, :2], goal[:2])
    assert plan.poses[0, 2] == start[2] and plan.poses[-1, 2] == goal[2]
    steps = np.diff(plan.poses[:, :2], axis=0)
    assert np.all(np.linalg.norm(steps, axis=1) <= 0.25 + 1e-9)
    np.testing.assert_allclose(plan.poses[1:-1, 2], np.arctan2(steps[1:, 1], steps[1:, 0]), atol=1e-12)
    # exact clearance along the whole path, at every height of the band, is above the robot radius
    band = ell.in_band(BAND.z_min, BAND.z_max)
    xy = _dense_polyline(plan.poses)
    for z in np.linspace(BAND.z_min, BAND.z_max, 5):
        d = band.min_distance(np.column_stack([xy, np.full(len(xy), z)]))
        assert d.min() > BAND.robot_radius


def test_clearance_is_a_lower_bound_of_the_exact_distance() -> None:
    ell = _scene(_wall(-3.0, 1.5), _wall(-1.0, 3.0, x=1.5))
    cmap = build_clearance_map(ell, GRID, BAND)
    xs, ys = GRID.centers()
    gx, gy = np.meshgrid(xs, ys)
    free = ~cmap.obstacle
    rng = np.random.default_rng(0)
    # random points inside random free cells, random heights in the band
    idx = rng.choice(np.flatnonzero(free.ravel()), 300, replace=False)
    off = rng.uniform(-0.05, 0.05, (300, 2))
    pts = np.column_stack(
        [gx.ravel()[idx] + off[:, 0], gy.ravel()[idx] + off[:, 1], rng.uniform(0.15, 1.0, 300)]
    )
    exact = ell.in_band(BAND.z_min, BAND.z_max).min_distance(pts)
    assert np.all(exact >= cmap.clearance.ravel()[idx] - 1e-9)
    assert cmap.obstacle[:, GRID.world_to_cell(0.0, 0.0)[1]].sum() >= 40  # the wall is there


def test_no_path_raises_naming_start_and_goal() -> None:
    cmap = build_clearance_map(_scene(_wall(-3.2, 3.2)), GRID, BAND)
    with pytest.raises(NoPathError, match=r"start \(-2\.000, 0\.500\).*goal \(2\.000, -0\.500\)"):
        plan_path(cmap, (-2.0, 0.5), (2.0, -0.5))


def test_blocked_endpoint_raises_or_snaps() -> None:
    cmap = build_clearance_map(_scene(_wall(-3.0, 1.5)), GRID, BAND)
    with pytest.raises(BlockedEndpointError, match="start"):
        plan_path(cmap, (0.05, 0.0), (2.0, 0.0))
    with pytest.raises(BlockedEndpointError, match="goal .* outside"):
        plan_path(cmap, (-2.0, 0.0), (9.0, 0.0))
    plan = plan_path(cmap, (0.05, 0.0), (2.0, 0.0), PlannerConfig(snap_radius=0.6))
    iy, ix = GRID.world_to_cell(*plan.poses[0, :2])
    assert not cmap.occupied[iy, ix]


def test_loss_map_steers_the_path() -> None:
    ell = _scene(_wall(-1.5, 1.5))  # gaps at both ends: symmetric detours
    cmap = build_clearance_map(ell, GRID, BAND)
    xs, ys = GRID.centers()
    upper = np.broadcast_to((ys > 0)[:, None], (GRID.ny, GRID.nx)).astype(float)
    cfg = PlannerConfig(loss_weight=5.0)
    via_low = plan_path(cmap, (-2.0, 0.0), (2.0, 0.0), cfg, loss_map=upper)
    via_high = plan_path(cmap, (-2.0, 0.0), (2.0, 0.0), cfg, loss_map=1.0 - upper)
    assert via_low.poses[:, 1].max() < 0.2 and via_low.poses[:, 1].min() < -1.5
    assert via_high.poses[:, 1].min() > -0.2 and via_high.poses[:, 1].max() > 1.5


def test_resample_path_spacing_and_yaw() -> None:
    poses = resample_path(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]), 0.3)
    steps = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    assert np.all(steps <= 0.3 + 1e-9) and len(poses) == 8
    np.testing.assert_allclose(poses[-1, :2], [1.0, 1.0])
    assert poses[0, 2] == 0.0 and poses[-1, 2] == pytest.approx(np.pi / 2)


def test_corner_poses_bound_the_heading_change_between_views() -> None:
    from pipeline.nav.astar import corner_poses

    deg = math.radians
    # a door off a corridor: 20 -> 78 -> 120 deg; at 30 deg one view goes into each turn, halfway in pose and heading
    p = np.array([[3.6, 4.0, deg(20)], [4.1, 4.2, deg(78)], [4.2, 4.6, deg(120)], [3.9, 5.0, deg(138)]])
    q = corner_poses(p, 30.0)
    assert q.shape == (6, 3)
    np.testing.assert_array_equal(q[[0, 2, 4, 5]], p)  # every input pose kept, in order
    np.testing.assert_allclose(q[1], [3.85, 4.1, deg(49)])
    np.testing.assert_allclose(q[3], [4.15, 4.4, deg(99)])
    steps = np.degrees(np.abs(np.remainder(np.diff(q[:, 2]) + math.pi, 2 * math.pi) - math.pi))
    assert steps.max() <= 30.0 + 1e-9
    # the shorter way round across the +-180 deg seam: 170 -> -170 is a 20 deg left turn, in 5 deg views
    seam = corner_poses(np.array([[0.0, 0.0, deg(170)], [0.0, 1.0, deg(-170)]]), 5.0)
    assert np.degrees(seam[:, 2]) == pytest.approx([170.0, 175.0, 180.0, -175.0, -170.0])
    # straight paths, step 0 and single poses: unchanged
    np.testing.assert_array_equal(corner_poses(p, 90.0), p)
    np.testing.assert_array_equal(corner_poses(p, 0.0), p)
    assert corner_poses(p[:1], 10.0).shape == (1, 3)


def test_turn_poses_lead_the_robot_round_to_the_path() -> None:
    from pipeline.nav.astar import turn_poses

    # the path starts behind the robot (160 deg to its left): four views 40 deg apart, the last facing it
    start = (1.0, 2.0, 0.0)
    toward = (1.0 + math.cos(math.radians(160)), 2.0 + math.sin(math.radians(160)))
    p = turn_poses(start, toward, 45.0)
    assert p.shape == (4, 3) and np.allclose(p[:, :2], [1.0, 2.0])
    assert np.degrees(p[:, 2]) == pytest.approx([40.0, 80.0, 120.0, 160.0])
    # the shorter way round, across the +-180 deg seam: from 170 deg to -100 deg is a 90 deg left turn
    q = turn_poses((0.0, 0.0, math.radians(170)), (math.cos(math.radians(-100)), math.sin(math.radians(-100))), 45)
    assert np.degrees(q[:, 2]) == pytest.approx([-145.0, -100.0])
    # a path already within step_deg of the heading, or step_deg 0: no views
    assert turn_poses(start, (2.0, 2.5), 45.0).shape == (0, 3)
    assert turn_poses(start, toward, 0.0).shape == (0, 3)
