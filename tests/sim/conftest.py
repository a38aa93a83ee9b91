"""Shared fixtures for the simulator tests (small scenes, built once per session)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.scenes import Scene, build_scene


@pytest.fixture(scope="session")
def tiny() -> Scene:
    """The ``tiny`` env (one 4 x 4 m room with furniture)."""
    return build_scene("tiny")


@pytest.fixture(scope="session")
def tiny_grid(tiny: Scene) -> OccupancyGrid:
    """Occupancy grid of ``tiny`` for the default robot radius."""
    return OccupancyGrid.from_scene(tiny, robot_radius=0.18)


def write_toml(dirpath: Path, name: str, text: str) -> Path:
    """Write a scene definition file into a temporary definitions folder."""
    p = dirpath / f"{name}.toml"
    p.write_text(text, encoding="utf-8")
    return p


EMPTY_ROOM = """
name = "empty"
seed = 5
texel_m = 0.05
[[rooms]]
name = "room"
rect = [0.0, 0.0, 5.0, 4.0]
furniture = 0
"""

TWO_ROOMS_NO_EXPLORE = """
name = "tworooms"
seed = 6
texel_m = 0.05
[[rooms]]
name = "main"
rect = [0.0, 0.0, 4.0, 3.0]
furniture = 0
[[rooms]]
name = "closed"
rect = [4.0, 0.0, 6.5, 3.0]
furniture = 0
no_explore = true
[[doors]]
rooms = ["main", "closed"]
at = 0.5
width = 1.0
"""
