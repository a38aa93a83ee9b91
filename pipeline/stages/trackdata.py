"""``trackdata``: tracking drives in one training scene, every state labelled by the expert (VNM training data).

:mod:`pipeline.sim.tracks` records episodes as deployment sees them (start at a random heading, target views
0.5 m apart along the shortest path, the goal image last) and labels each visited state with the noise-free
expert's waypoints and its steps to every target. Who drives is ``driver``:

* ``expert``: the expert with DART noise on the executed command (the noise only decides the states);
* ``policy``: the NoMaD of the ``vnm`` input, following the targets in closed loop as in ``rollout``
  (DAgger: the learner's own states, labelled by the expert). The ``vnm`` stage asks for these with
  ``vnm.rounds``; each round's policy is the previous round's checkpoint.

Only ``train-<k>`` scenes are accepted. Output ``trackdata.mcap``: ``/trackdata/summary`` (Scalars) and the
arrays as ``.npy`` sidecars (frames, poses, per-frame episode, actions, target steps and passed flags, target
images, poses and episode), read back by :func:`pipeline.artefacts.trackdata.read_tracks`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from pipeline.artefacts.scene import load_scene
from pipeline.artefacts.trackdata import TOPICS, TrackData, write_tracks
from pipeline.config import FIXED, check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import ConfigError
from pipeline.io.mcap_io import timestamp
from pipeline.io.schemas import pb
from pipeline.stages.common import GRID_RESOLUTION, CameraFields, scene_grid

if TYPE_CHECKING:
    from pipeline.sim.robot import RobotConfig
    from pipeline.sim.tracks import TrackConfig, TrackEpisode



def _tracks() -> TrackConfig:
    from pipeline.sim.tracks import TrackConfig

    return TrackConfig()


def _robot() -> RobotConfig:
    from pipeline.sim.robot import RobotConfig

    return RobotConfig()


@dataclass(frozen=True)
class TrackDataConfig(CameraFields):
    """Args:
    env: a training scene (train-<k>).
    seed: episodes, start offsets and noise.
    driver: expert (with DART noise) or policy (the vnm input's NoMaD in closed loop: DAgger).
    tracks: the drives (:class:`pipeline.sim.tracks.TrackConfig`): ``num_frames`` (frames to record),
        ``min_geodesic``, ``max_geodesic`` (episode length range, m), ``start_offset_m`` (start position offset
        from the path start, std, m), ``noise_w`` (turn-rate noise on the executed command, std, rad/s),
        ``burst_prob`` (per-step probability of a burst of random commands), ``off_path`` (how a state far off
        the path is labelled: ``goal``, a fresh shortest path to the goal, or ``rejoin``, back to the path just
        ahead, then along it, towards the targets)... Set by the stage: ``seed`` (from ``seed``);
        ``max_episode_frames`` is policy_max_frames + 1 with driver=policy.
    policy_max_frames: frames after which a policy-driven episode is abandoned.
    robot: the simulated robot (:class:`pipeline.sim.robot.RobotConfig`); its radius also inflates the grid.
    grid_resolution: cell size (m) of the traversability grid.
    """

    env: str = "train-0"
    seed: int = 0
    driver: Literal["expert", "policy"] = "expert"
    tracks: TrackConfig = field(default_factory=_tracks, metadata={FIXED: ("seed",)})
    policy_max_frames: int = 150
    robot: RobotConfig = field(default_factory=_robot)
    grid_resolution: float = GRID_RESOLUTION

    def __post_init__(self) -> None:
        check_range("trackdata", "tracks.num_frames", self.tracks.num_frames, 1, 1_000_000)
        check_range("trackdata", "policy_max_frames", self.policy_max_frames, 2, 100_000)
        if not self.env.startswith("train-"):
            raise ConfigError(f"trackdata.env: {self.env!r} is not a training scene (train-<k>): VNM training "
                              "data never comes from validation or test envs")


# DAgger's learner (driver=policy): the vnm artefact's loader and the driver, imported by name.
POLICY_CODE = ("pipeline.artefacts.vnm", "pipeline.vnm.driver")


def _deps(cfg: TrackDataConfig) -> dict[str, Dep]:
    deps = {"scene": Dep("scene", {"env": cfg.env})}
    if cfg.driver == "policy":
        deps["vnm"] = Dep("vnm")
    return deps


def _save(ctx: StageContext, w: Any, episodes: list[TrackEpisode]) -> dict[str, float]:
    arrays: dict[str, NDArray[Any]] = {
        "frames": np.concatenate([e.frames for e in episodes]),
        "poses": np.concatenate([e.poses for e in episodes]),
        "episode": np.concatenate([np.full(len(e.frames), i, np.int32) for i, e in enumerate(episodes)]),
        "actions": np.concatenate([e.actions for e in episodes]).astype(np.float32),
        "target_images": np.concatenate([e.target_images for e in episodes]),
        "target_poses": np.concatenate([e.target_poses for e in episodes]),
        "target_episode": np.concatenate([np.full(len(e.target_poses), i, np.int32)
                                          for i, e in enumerate(episodes)]),
    }
    m_max = max(e.target_steps.shape[1] for e in episodes)
    steps = np.full((len(arrays["frames"]), m_max), np.nan, np.float32)
    passed = np.zeros((len(arrays["frames"]), m_max), bool)
    row = 0
    for e in episodes:
        n, m = e.target_steps.shape
        steps[row : row + n, :m] = e.target_steps
        passed[row : row + n, :m] = e.target_passed
        row += n
    arrays["target_steps"], arrays["target_passed"] = steps, passed
    write_tracks(ctx.path, w, TrackData(**arrays))
    return {"frames": float(len(arrays["frames"])), "episodes": float(len(episodes)),
            "targets": float(len(arrays["target_poses"]))}


@stage("trackdata", config=TrackDataConfig, deps=_deps, topics=TOPICS,
       code=("pipeline.sim",), code_for=lambda cfg: POLICY_CODE if cfg.driver == "policy" else (),
       libs=("numpy", "open3d", "torch"),
       description="tracking drives in a training scene labelled by the expert (DART noise or DAgger policy)")
def trackdata_stage(ctx: StageContext, cfg: TrackDataConfig) -> None:
    import importlib
    from dataclasses import replace

    from pipeline.sim.render import Renderer
    from pipeline.sim.tracks import tracking_drives

    scene = load_scene(ctx.input("scene"))
    grid = scene_grid(scene, cfg.robot.radius, cfg.grid_resolution)
    renderer = Renderer(scene, cfg.camera())
    tcfg = replace(cfg.tracks, seed=cfg.seed)
    if cfg.driver == "policy":
        tcfg = replace(tcfg, max_episode_frames=cfg.policy_max_frames + 1)
    with ctx.progress(tcfg.num_frames, f"tracking drives ({cfg.driver}) in {cfg.env}") as advance:
        def on_progress(done: int, total: int) -> None:
            del done, total
            advance()

        if cfg.driver == "policy":
            # By name (and in the key through code_for): the expert's drives do not depend on the model's code.
            load, drives = (importlib.import_module(POLICY_CODE[0]).load_vnm,
                            importlib.import_module(POLICY_CODE[1]).policy_drives)
            episodes = drives(renderer, grid, cfg.robot, tcfg, load(ctx.input("vnm")), cfg.seed,
                              cfg.policy_max_frames, on_progress)
        else:
            episodes = tracking_drives(renderer, grid, cfg.robot, tcfg, None, on_progress)
    with ctx.writer() as w:
        summary = _save(ctx, w, episodes)
        w.write("/trackdata/summary", pb.Scalars(timestamp=timestamp(0), step=0, values=summary), 0)
    ctx.log(f"{cfg.env}: {int(summary['episodes'])} episodes, {int(summary['frames'])} frames ({cfg.driver})")

