"""Differential-drive robot: limits, kinematics, staying in free space, odometry noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.sim.errors import ConfigError
from pipeline.sim.meshbuild import MeshBuilder
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.robot import RobotConfig, RobotSim


def test_commands_are_clamped(tiny_grid: OccupancyGrid) -> None:
    sim = RobotSim(tiny_grid, RobotConfig(), (2.0, 2.0, 0.0), np.random.default_rng(0))
    assert sim.clamp(1.0, 5.0) == (0.25, 0.5)
    assert sim.clamp(-0.3, -2.0) == (0.0, -0.5)
    assert sim.clamp(float("nan"), 0.1) == (0.0, 0.1)


def test_kinematics_in_open_space_and_noise_free_odometry(tiny_grid: OccupancyGrid) -> None:
    cfg = RobotConfig(odom_noise_v=0.0, odom_noise_w=0.0)
    sim = RobotSim(tiny_grid, cfg, (1.4, 2.0, 0.0), np.random.default_rng(0))
    for _ in range(4):
        r = sim.step(0.25, 0.0)
    assert r.pose[0] == pytest.approx(1.4 + 0.5) and r.pose[1] == pytest.approx(2.0)
    assert r.odom == pytest.approx((0.5, 0.0, 0.0))
    assert sim.t == pytest.approx(2.0)
    # Arc: v = 0.2, w = 0.4 for 0.5 s -> turns 0.2 rad on a circle of radius 0.5 m.
    sim2 = RobotSim(tiny_grid, cfg, (2.0, 2.0, 0.0), np.random.default_rng(0))
    r2 = sim2.step(0.2, 0.4)
    assert r2.pose[2] == pytest.approx(0.2)
    assert r2.pose[0] == pytest.approx(2.0 + 0.5 * math.sin(0.2))
    assert r2.pose[1] == pytest.approx(2.0 + 0.5 * (1 - math.cos(0.2)))
    assert not r2.collided


def test_robot_never_leaves_free_space_on_a_long_random_drive(tiny_grid: OccupancyGrid) -> None:
    rng = np.random.default_rng(42)
    start = tuple(tiny_grid.sample_free(rng)) + (0.0,)
    sim = RobotSim(tiny_grid, RobotConfig(), start, np.random.default_rng(1))  # type: ignore[arg-type]
    collisions, travelled = 0, 0.0
    for _ in range(1500):
        r = sim.step(rng.uniform(0.1, 0.3), rng.uniform(-0.6, 0.6))
        assert tiny_grid.is_free(r.pose[0], r.pose[1])
        collisions += r.collided
        travelled += r.moved
    assert collisions > 20  # the drive really pushed against obstacles
    assert travelled > 15.0  # and it kept moving (sliding), not stuck


def test_robot_slides_along_a_wall() -> None:
    mb = MeshBuilder(0.5)
    mb.add_quad((0, 0, 0), (4, 0, 0), (0, 4, 0), "floor")
    for box in [
        (-0.1, -0.1, 0, 4.1, 0.0, 2),
        (-0.1, 4.0, 0, 4.1, 4.1, 2),
        (-0.1, 0, 0, 0.0, 4, 2),
        (4.0, 0, 0, 4.1, 4, 2),
    ]:
        mb.add_box(box, "wall")
    grid = OccupancyGrid.from_mesh(*mb.geometry(), robot_radius=0.18, resolution=0.05)
    ys = np.arange(0.0, 1.0, 0.01)
    y_min = ys[[grid.is_free(2.0, y) for y in ys]].min()
    sim = RobotSim(grid, RobotConfig(), (1.0, y_min + 0.1, -math.pi / 4), np.random.default_rng(0))
    for _ in range(6):
        r = sim.step(0.25, 0.0)
    assert r.collided
    assert r.pose[1] < y_min + 0.05  # pushed against the wall
    assert r.pose[0] > 1.0 + 0.4  # and slid along it (x component kept)
    assert grid.is_free(r.pose[0], r.pose[1])


def test_odometry_noise_is_seeded(tiny_grid: OccupancyGrid) -> None:
    def run(seed: int) -> tuple[float, float, float]:
        sim = RobotSim(
            tiny_grid,
            RobotConfig(odom_noise_v=0.05, odom_noise_w=0.05, odom_noise_w_add=0.01),
            (1.0, 2.0, 0.0),
            np.random.default_rng(seed),
        )
        for _ in range(10):
            r = sim.step(0.2, 0.1)
        return r.odom

    assert run(3) == run(3)
    assert run(3) != run(4)
    truth = RobotSim(
        tiny_grid, RobotConfig(odom_noise_v=0.0, odom_noise_w=0.0), (1.0, 2.0, 0.0), np.random.default_rng(0)
    )
    for _ in range(10):
        t = truth.step(0.2, 0.1)
    assert math.dist(run(3)[:2], t.odom[:2]) < 0.1  # noisy but close


def test_bad_config_and_start_raise(tiny_grid: OccupancyGrid) -> None:
    with pytest.raises(ConfigError, match="v_max"):
        RobotConfig(v_max=0.0)
    with pytest.raises(ConfigError, match="odom_noise_w"):
        RobotConfig(odom_noise_w=-1.0)
    with pytest.raises(ConfigError, match="free space"):
        RobotSim(tiny_grid, RobotConfig(), (-3.0, 0.0, 0.0), np.random.default_rng(0))
