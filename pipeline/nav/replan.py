"""Recovery for the ``gsplatvnm-replan`` method: re-localise in the splat, re-plan A*, re-render the targets.

The paper's GSplatVNM plans once, from the start image's pose estimate, and leaves recovery to future work.
When the navigator reports lost, or its closest node has not advanced for ``patience`` ticks (it believes it
makes no progress along the sequence), :class:`Replanner` finds the current observation's pose in the splat
(the same pose search as the start and goal images), plans A* from there to the goal estimate on the same
clearance map and renders a new target sequence, which the navigator follows from its first node.
Everything runs in the splat's frame, from what the robot sees: no ground truth.

The pieces are passed in as callables so that this module holds only the policy (:class:`StallMonitor`) and
the sequence it builds; ``pipeline.stages.rollout`` wires them to the splat, localize and plan artefacts.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.nav.errors import NavInputError

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class ReplanConfig:
    """Attributes:
    patience: ticks without the navigator's closest node passing its best so far before a re-plan
        (0 = only when the navigator reports lost).
    max_replans: re-plans per episode at most (each costs one pose search in the splat).
    """

    patience: int = 60
    max_replans: int = 3

    def __post_init__(self) -> None:
        if self.patience < 0 or self.max_replans < 0:
            raise NavInputError(f"patience and max_replans must be >= 0, got {self.patience}, {self.max_replans}")


class StallMonitor:
    """Decides when to re-plan: the navigator lost, or no new furthest closest node for ``patience`` ticks."""

    def __init__(self, cfg: ReplanConfig) -> None:
        self.cfg = cfg
        self.replans = 0
        self.best = -1
        self.since = 0

    def reset(self) -> None:
        """A new target sequence: progress is counted from its first node."""
        self.best = -1
        self.since = 0

    def update(self, closest_node: int, lost: bool) -> bool:
        """Account one tick; True when a re-plan is due now (and allowed)."""
        if closest_node > self.best:
            self.best, self.since = closest_node, 0
        else:
            self.since += 1
        due = lost or (self.cfg.patience > 0 and self.since >= self.cfg.patience)
        if not due or self.replans >= self.cfg.max_replans:
            return False
        self.replans += 1
        self.reset()
        return True


@dataclass(frozen=True)
class Replan:
    """One re-plan: where the robot was found (splat frame) and the new targets (renders, then the goal image);
    ``ok`` False (with ``reason``) when no path was found: the navigator keeps its targets."""

    estimate: Any  # pipeline.nav.posesearch.PoseEstimate
    poses: F64  # (M, 3) planned poses from the estimate to the goal estimate, the estimate first
    images: NDArray[np.uint8]  # (M, H, W, 3): renders of poses[1:], then the goal image
    ok: bool
    reason: str


@dataclass(frozen=True)
class Replanner:
    """Builds a new target sequence from the current observation.

    Attributes:
        localize: ``(rgb (H, W, 3), seed) -> PoseEstimate`` in the splat (with ``.x, .y, .yaw``).
        plan: ``(start (3,), goal (3,)) -> poses (M, 3)``; raises ``ValueError`` when there is no path.
        render: ``poses (K, 3) -> images (K, H, W, 3)`` uint8 renders in the splat.
        goals: goal pose estimate (splat frame) per episode index.
        goal_images: the goal image per episode index (the last target, as in the paper).
    """

    localize: Callable[[NDArray[np.uint8], int], Any]
    plan: Callable[[F64, F64], F64]
    render: Callable[[F64], NDArray[np.uint8]]
    goals: dict[int, F64]
    goal_images: dict[int, NDArray[np.uint8]]

    def replan(self, episode: int, obs_rgb: NDArray[np.uint8], seed: int) -> Replan:
        """Re-localise ``obs_rgb`` and plan to the episode's goal estimate."""
        est = self.localize(obs_rgb, seed)
        start = np.array([est.x, est.y, est.yaw], dtype=np.float64)
        goal = self.goals[episode]
        empty = np.zeros((0, 3))
        try:
            poses = np.asarray(self.plan(start, goal), dtype=np.float64).reshape(-1, 3)
        except ValueError as err:  # NoPathError / BlockedEndpointError
            return Replan(est, empty, np.zeros((0, 1, 1, 3), np.uint8), False, str(err))
        views = poses[1:]  # the first pose is where the robot is: its own observation
        goal_img = self.goal_images[episode]
        rendered = self.render(views) if len(views) else np.zeros((0, *goal_img.shape), np.uint8)
        if rendered.shape[1:] != goal_img.shape:
            raise NavInputError(f"render: images {rendered.shape[1:]} differ from the goal image {goal_img.shape}")
        return Replan(est, poses, np.concatenate([rendered, goal_img[None]]), True, "")
