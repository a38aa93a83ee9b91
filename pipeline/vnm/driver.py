"""DAgger's learner as a driver of tracking drives (:class:`pipeline.sim.tracks.Driver`): NoMaD in its navigation
loop, following the episode's target views.

The ``trackdata`` stage imports this module (and the ``vnm`` artefact's loader) by name, and only for
``driver=policy``, so that the cache key of the expert's drives (the training data of every recipe) does not cover
the model's code: changing NoMaD does not invalidate them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from pipeline.vnm.navigate import Navigator, episode_navigator, simulator_navigator
from pipeline.vnm.threads import single_thread

if TYPE_CHECKING:
    from pipeline.sim.occupancy import OccupancyGrid
    from pipeline.sim.render import Renderer
    from pipeline.sim.robot import RobotConfig
    from pipeline.sim.tracks import TrackConfig, TrackEpisode


class PolicyDriver:
    """A NoMaD navigator following the episode's targets (the rollout stage's default loop settings,
    :func:`pipeline.vnm.navigate.simulator_navigator`).

    Args:
        vnm: the loaded ``vnm`` artefact (:class:`pipeline.artefacts.vnm.LoadedVnm`).
        seed: seed of the navigators (one per episode).
        max_frames: ticks after which the learner gives up (the episode ends there).
    """

    def __init__(self, vnm: Any, seed: int, max_frames: int) -> None:
        self.vnm, self.seed, self.max_frames = vnm, seed, max_frames
        self.nav: Any = None
        self.episodes = 0
        self.ticks = 0

    def reset(self, episode: TrackEpisode) -> None:
        cfg = episode_navigator(simulator_navigator(), self.vnm.metres_per_unit, self.seed, self.episodes)
        self.nav = Navigator(self.vnm.model, episode.target_images, cfg)
        self.episodes += 1
        self.ticks = 0

    def command(self, rgb: NDArray[np.uint8], pose: tuple[float, float, float],
                expert: tuple[float, float]) -> tuple[float, float] | None:
        del pose, expert
        self.ticks += 1
        out = self.nav.step(rgb)
        if out.reached or self.ticks >= self.max_frames:
            return None  # the learner stopped (or gave up): the episode ends here
        return out.v, out.w


def policy_drives(renderer: Renderer, grid: OccupancyGrid, robot: RobotConfig, cfg: TrackConfig, vnm: Any,
                  seed: int, max_frames: int, on_progress: Callable[[int, int], None] | None = None
                  ) -> list[TrackEpisode]:
    """Tracking drives driven by a loaded NoMaD (``vnm.model``, ``vnm.metres_per_unit``: a
    :class:`pipeline.artefacts.vnm.LoadedVnm`), torch single-threaded as in rollout, each state labelled by the
    expert."""
    from pipeline.sim.tracks import tracking_drives

    driver = PolicyDriver(vnm, seed, max_frames)
    with single_thread():
        return tracking_drives(renderer, grid, robot, cfg, driver, on_progress)
