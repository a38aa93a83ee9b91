"""The gsplatvnm-replan policy: when it re-plans, and the target sequence a re-plan builds."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.nav.errors import NavInputError, NoPathError
from pipeline.nav.replan import ReplanConfig, Replanner, StallMonitor


def test_stall_monitor_fires_after_patience_ticks_without_a_new_furthest_node() -> None:
    m = StallMonitor(ReplanConfig(patience=3, max_replans=2))
    # progress 0, 1, 2 then stuck at 2 (and a step back to 1 is no progress either)
    fired = [m.update(n, lost=False) for n in (0, 1, 2, 2, 1, 2)]
    assert fired == [False, False, False, False, False, True]
    assert m.replans == 1
    # after a re-plan the new sequence counts from its first node again
    assert [m.update(n, lost=False) for n in (0, 0, 0, 0)] == [False, False, False, True]
    assert m.replans == 2
    # the budget is spent: neither a stall nor "lost" re-plans any more
    assert not any(m.update(0, lost=True) for _ in range(10)) and m.replans == 2


def test_stall_monitor_lost_fires_at_once_and_patience_zero_means_only_lost() -> None:
    m = StallMonitor(ReplanConfig(patience=0, max_replans=5))
    assert not any(m.update(0, lost=False) for _ in range(100))
    assert m.update(0, lost=True)
    with pytest.raises(NavInputError):
        ReplanConfig(patience=-1)


def _replanner(plan):  # type: ignore[no-untyped-def]
    goal_img = np.full((6, 8, 3), 200, np.uint8)
    seen: dict[str, object] = {}

    def localize(rgb: np.ndarray, seed: int) -> SimpleNamespace:
        seen["seed"] = seed
        return SimpleNamespace(x=float(rgb[0, 0, 0]), y=0.0, yaw=0.5)

    def render(poses: np.ndarray) -> np.ndarray:
        return np.stack([np.full((6, 8, 3), int(10 * p[0]), np.uint8) for p in poses])

    rp = Replanner(localize=localize, plan=plan, render=render, goals={3: np.array([4.0, 0.0, 0.0])},
                   goal_images={3: goal_img})
    return rp, goal_img, seen


def test_replan_renders_the_new_path_after_the_robot_and_ends_with_the_goal_image() -> None:
    calls = []

    def plan(s: np.ndarray, g: np.ndarray) -> np.ndarray:
        calls.append((s.copy(), g.copy()))
        xs = np.arange(s[0], g[0] + 1e-9, 0.5)
        return np.column_stack([xs, np.zeros_like(xs), np.zeros_like(xs)])

    rp, goal_img, seen = _replanner(plan)
    obs = np.full((6, 8, 3), 2, np.uint8)  # localises at x = 2
    out = rp.replan(3, obs, seed=17)
    assert out.ok and seen["seed"] == 17
    np.testing.assert_allclose(calls[0][0], [2.0, 0.0, 0.5])  # from the estimate, with its heading
    np.testing.assert_allclose(calls[0][1], [4.0, 0.0, 0.0])  # to the episode's goal estimate
    np.testing.assert_allclose(out.poses[:, 0], [2.0, 2.5, 3.0, 3.5, 4.0])
    # the robot's own position is not a target: renders of poses[1:], then the goal image
    assert out.images.shape == (5, 6, 8, 3)
    assert [int(im[0, 0, 0]) for im in out.images[:4]] == [25, 30, 35, 40]
    assert np.array_equal(out.images[-1], goal_img)


def test_replan_without_a_path_keeps_the_estimate_and_says_why() -> None:
    def plan(s: np.ndarray, g: np.ndarray) -> np.ndarray:
        raise NoPathError("no collision-free path from start (2.000, 0.000) to goal (4.000, 0.000)")

    rp, _, _ = _replanner(plan)
    out = rp.replan(3, np.full((6, 8, 3), 2, np.uint8), seed=0)
    assert not out.ok and "no collision-free path" in out.reason
    assert out.estimate.x == 2.0 and len(out.poses) == 0 and len(out.images) == 0
