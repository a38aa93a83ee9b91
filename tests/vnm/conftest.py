"""Shared fixtures for the VNM tests: a tiny numpy ray-cast "room" renderer and synthetic trajectories."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from pipeline.vnm.dataset import Trajectory

ROOM = 3.0  # half-size of the square room (m)


def render_room(
    x: float, y: float, yaw: float, width: int = 32, height: int = 32, hfov: float = np.deg2rad(100)
) -> NDArray[np.uint8]:
    """Render a square room with smoothly coloured walls seen from (x, y, yaw) (pinhole columns).

    Args:
        x: robot x (m), inside (-ROOM, ROOM).
        y: robot y (m).
        yaw: heading (rad).
        width: image width.
        height: image height.
        hfov: horizontal field of view (rad).

    Returns:
        (height, width, 3) uint8 image.
    """
    u = (np.arange(width) + 0.5) / width
    bearing = yaw + np.arctan((0.5 - u) * 2 * np.tan(hfov / 2))
    dx, dy = np.cos(bearing), np.sin(bearing)
    with np.errstate(divide="ignore"):
        tx = np.where(dx > 0, (ROOM - x) / dx, np.where(dx < 0, (-ROOM - x) / dx, np.inf))
        ty = np.where(dy > 0, (ROOM - y) / dy, np.where(dy < 0, (-ROOM - y) / dy, np.inf))
    t = np.minimum(tx, ty)
    hx, hy = x + t * dx, y + t * dy
    s = np.where(tx < ty, np.where(dx > 0, hy, 8 * ROOM - hy), np.where(dy > 0, 4 * ROOM - hx, 6 * ROOM + hx))
    col = np.stack([np.sin(s * 1.3), np.sin(s * 0.7 + 2.0), np.sin(s * 2.9 + 4.0)], -1) * 0.4 + 0.5
    half = np.clip(0.6 * height / t, 1, height / 2)
    rows = np.arange(height)[:, None] + 0.5 - height / 2
    wall = np.abs(rows) < half[None, :]
    img = np.where(wall[..., None], col[None], np.where(rows[..., None] > 0, 0.25, 0.85))
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def make_trajectory(seed: int, n: int = 30, size: int = 32, name: str = "") -> Trajectory:
    """A smooth random drive in the room at 0.5 s steps (v <= 0.25 m/s, |w| <= 0.5 rad/s), rendered."""
    rng = np.random.default_rng(seed)
    pose = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi)])
    poses, imgs = [], []
    w = 0.0
    for _ in range(n):
        poses.append(pose.copy())
        imgs.append(render_room(*pose, width=size, height=size))
        w = float(np.clip(w + rng.normal(0, 0.15), -0.5, 0.5))
        v = 0.2
        # steer back towards the centre when close to a wall
        if np.max(np.abs(pose[:2])) > ROOM - 0.8:
            ang = np.arctan2(-pose[1], -pose[0]) - pose[2]
            w = float(np.clip(np.arctan2(np.sin(ang), np.cos(ang)), -0.5, 0.5))
        pose = pose + 0.5 * np.array([v * np.cos(pose[2]), v * np.sin(pose[2]), w])
    return Trajectory(np.stack(imgs), np.array(poses), metric_waypoint_spacing=0.1, name=name or f"t{seed}")


@pytest.fixture(scope="session")
def tiny_trajectories() -> list[Trajectory]:
    """Three short synthetic trajectories (30 frames, 32x32)."""
    return [make_trajectory(s) for s in range(3)]


@pytest.fixture(scope="session")
def tiny_config():  # type: ignore[no-untyped-def]
    """The small configuration at 32x32 input (fast CPU tests, same code paths)."""
    from dataclasses import replace

    from pipeline.vnm.model import NomadConfig

    return replace(NomadConfig.small(), image_size=(32, 32))
