"""``explore``: drive the robot through the scene and record the image DB (one frame every 0.5 s).

With ``log`` set (``-p log=robot.bag``) the DB comes from a recorded robot log instead of the simulator
(:mod:`pipeline.ingest`: a ROS 1 bag, a ROS 2 bag (folder, ``.db3`` or ``.mcap``) or a Foxglove-protobuf MCAP):
its frames sampled every ``log_period_s``, at most ``db_size``, resized to ``width`` x ``height`` (same aspect),
the intrinsics from its CameraInfo, the odometry from its Odometry topic or TF. The odometry frame is the world
frame, and with no ground truth in a log, ``pose_gt`` is that odometry (metadata ``gsplatvnm.log`` says so);
sfm, splat and the stages after them run on it unchanged.

``mode=frontier`` (default) is frontier exploration, the image DB of the paper. ``mode=goals`` records goal
drives instead (:mod:`pipeline.sim.drives`: independent shortest-path drives from random poses to random goals,
numbered in ``RobotState.segment``), the VNM's training data in which the goal decides the motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from pipeline.artefacts.explore import LOG_METADATA, TOPICS, ExploreWriter
from pipeline.artefacts.scene import load_scene
from pipeline.config import FIXED, check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import ConfigError
from pipeline.geometry import pose2d_to_matrix
from pipeline.io.mcap_io import seconds_to_ns
from pipeline.stages.common import GRID_RESOLUTION, CameraFields, scene_grid

if TYPE_CHECKING:
    from pipeline.sim.drives import DriveConfig
    from pipeline.sim.explore import ExploreConfig
    from pipeline.sim.robot import RobotConfig


def _robot() -> RobotConfig:
    from pipeline.sim.robot import RobotConfig

    return RobotConfig()


def _frontier() -> ExploreConfig:
    from pipeline.sim.explore import ExploreConfig

    return ExploreConfig()


def _drives() -> DriveConfig:
    from pipeline.sim.drives import DriveConfig

    return DriveConfig()


@dataclass(frozen=True)
class ExploreStageConfig(CameraFields):
    """Args:
    db_size: images to record (one per 0.5 s robot step).
    seed: start pose, odometry noise and exploration choices.
    robot: the simulated robot (:class:`pipeline.sim.robot.RobotConfig`: ``radius``, also the traversability
        grid's inflation; ``odom_noise_v``, ``odom_noise_w``, the multiplicative wheel-odometry noise...).
    grid_resolution: cell size (m) of the traversability grid.
    image_format: jpeg (quality 95) or png.
    depth: also record metric depth (RawImage 32FC1, for evaluation and the golden dataset).
    mode: frontier (exploration) or goals (goal drives for VNM training).
    frontier: mode=frontier: the exploration (:class:`pipeline.sim.explore.ExploreConfig`), e.g.
        ``initial_spin`` (start with a small circle to look around; tiny DBs for SfM are better without it).
        Set by the stage: ``db_size`` and ``seed`` (from the stage's).
    drives: mode=goals: the goal drives (:class:`pipeline.sim.drives.DriveConfig`), e.g. ``min_goal_m``,
        ``max_goal_m`` (geodesic length range of a drive). Set by the stage: ``num_frames`` (``db_size``) and
        ``seed``.
    log: a recorded robot log to take the DB from instead of the simulator (no scene is built).
    log_image_topic, log_camera_info_topic, log_odom_topic: its topics ('' detects; also ``log.image_topic``,
        ...).
    log_odom_frame, log_base_frame: TF frames when the odometry comes from TF ('' detects).
    log_period_s: sampling period of the log's frames (s).
    log_start_s: skip the log's first seconds.
    """

    db_size: int = 300
    seed: int = 0
    robot: RobotConfig = field(default_factory=_robot)
    grid_resolution: float = GRID_RESOLUTION
    image_format: Literal["jpeg", "png"] = "jpeg"
    depth: bool = False
    mode: Literal["frontier", "goals"] = "frontier"
    frontier: ExploreConfig = field(default_factory=_frontier, metadata={FIXED: ("db_size", "seed")})
    drives: DriveConfig = field(default_factory=_drives, metadata={FIXED: ("num_frames", "seed")})
    log: str = ""
    log_image_topic: str = field(default="", metadata={"aliases": ("log.image_topic",)})
    log_camera_info_topic: str = field(default="", metadata={"aliases": ("log.camera_info_topic",)})
    log_odom_topic: str = field(default="", metadata={"aliases": ("log.odom_topic",)})
    log_odom_frame: str = field(default="", metadata={"aliases": ("log.odom_frame",)})
    log_base_frame: str = field(default="", metadata={"aliases": ("log.base_frame",)})
    log_period_s: float = field(default=0.5, metadata={"aliases": ("log.period_s",)})
    log_start_s: float = field(default=0.0, metadata={"aliases": ("log.start_s",)})

    def __post_init__(self) -> None:
        check_range("explore", "db_size", self.db_size, 1, 100_000)
        d = self.drives
        check_range("explore", "drives.min_goal_m", d.min_goal_m, 0.1, 1000.0)
        check_range("explore", "drives.max_goal_m", d.max_goal_m, d.min_goal_m + 0.1, 1000.0)
        check_range("explore", "robot.odom_noise_v", self.robot.odom_noise_v, 0.0, 1.0)
        check_range("explore", "robot.odom_noise_w", self.robot.odom_noise_w, 0.0, 1.0)
        check_range("explore", "log_period_s", self.log_period_s, 0.01, 3600.0)
        check_range("explore", "log_start_s", self.log_start_s, 0.0, 1e9)


def _deps(cfg: ExploreStageConfig) -> dict[str, Dep]:
    return {} if cfg.log else {"scene": Dep("scene")}


def log_digest(log: str) -> dict[str, str]:
    """``{"log": sha256}`` of a recorded log (a folder: of its files' names and digests), so that another
    recording under the same name reruns the stage."""
    import hashlib

    from pipeline.core.hashing import sha256_file

    if not log:
        return {}
    p = Path(log).expanduser()
    if p.is_dir():
        h = hashlib.sha256()
        for f in sorted(q for q in p.rglob("*") if q.is_file()):
            h.update(f"{f.relative_to(p)}\0{sha256_file(f)}\n".encode())
        return {"log": h.hexdigest()}
    if not p.is_file():
        raise ConfigError(f"log: {p} not found")
    return {"log": sha256_file(p)}


@stage("explore", config=ExploreStageConfig, deps=_deps, topics=TOPICS,
       code=("pipeline.sim", "pipeline.ingest"), libs=("numpy", "open3d", "pillow", "rosbags"),
       external=lambda cfg: log_digest(cfg.log),
       description="exploration image DB: images, camera, poses, odometry (simulated, or from a robot log)")
def explore_stage(ctx: StageContext, cfg: ExploreStageConfig) -> None:
    if cfg.log:
        _ingest(ctx, cfg)
        return
    from pipeline.sim.drives import goal_drives
    from pipeline.sim.explore import explore
    from pipeline.sim.render import Renderer

    scene = load_scene(ctx.input("scene"))
    cam = cfg.camera()
    renderer = Renderer(scene, cam)
    robot = cfg.robot
    grid = scene_grid(scene, robot.radius, cfg.grid_resolution)
    with ctx.writer() as w, ctx.progress(cfg.db_size, "explore") as advance:
        out = ExploreWriter(w, cfg.image_format)
        out.calibration(renderer.K, cam.width, cam.height)
        if cfg.mode == "goals":
            dcfg = replace(cfg.drives, num_frames=cfg.db_size, seed=cfg.seed)
            frames = goal_drives(scene, renderer, robot, grid, dcfg)
        else:
            frames = explore(scene, renderer, robot, grid,
                             replace(cfg.frontier, db_size=cfg.db_size, seed=cfg.seed))
        for fr in frames:
            if fr.index == 0 and not np.isfinite(fr.depth[: fr.depth.shape[0] // 2]).any():
                ctx.log(f"warning: scene {scene.name}: no wall in the first frame (nothing above the horizon is "
                        "hit: the camera is above the scene; for a mesh check scene.up_axis / scene.floor_z)")
            out.frame(seconds_to_ns(fr.t), fr.index, fr.rgb, fr.T_world_cam, fr.odom, fr.pose_gt, fr.cmd[0],
                      fr.cmd[1], segment=fr.segment, depth=fr.depth if cfg.depth else None)
            advance()


def _ingest(ctx: StageContext, cfg: ExploreStageConfig) -> None:
    """The explore artefact of a recorded log (see the module docstring)."""
    from pipeline.geometry import camera_pose
    from pipeline.ingest import LogConfig, read_log
    from pipeline.io.images import resize_rgb, same_aspect

    lcfg = LogConfig(image_topic=cfg.log_image_topic, camera_info_topic=cfg.log_camera_info_topic,
                     odom_topic=cfg.log_odom_topic, odom_frame=cfg.log_odom_frame, base_frame=cfg.log_base_frame,
                     period_s=cfg.log_period_s, start_s=cfg.log_start_s, max_frames=cfg.db_size)
    log = read_log(Path(cfg.log).expanduser(), lcfg)
    intr = log.intrinsics
    if not same_aspect(intr.width, intr.height, cfg.width, cfg.height):
        raise ConfigError(f"explore.width/height: {cfg.width}x{cfg.height} has not the aspect of the log's "
                          f"'{log.image_topic}' frames ({intr.width}x{intr.height}); set -p width=... -p height=...")
    sx, sy = cfg.width / intr.width, cfg.height / intr.height
    K = np.diag([sx, sy, 1.0]) @ intr.K
    for note in log.notes:
        ctx.log(f"log: {note}")
    n = len(log.rgb)
    with ctx.writer() as w, ctx.progress(n, "ingest") as advance:
        out = ExploreWriter(w, cfg.image_format)
        w.add_metadata(LOG_METADATA, {
            "path": str(cfg.log), "kind": log.kind, "image_topic": log.image_topic,
            "camera_info_topic": log.camera_info_topic, "odom_topic": log.odom_topic, "frames": str(n),
            "source_size": f"{intr.width}x{intr.height}",
            "camera_mount": "tf" if log.T_base_cam is not None else f"level at cam_height={cfg.cam_height}",
            "ground_truth": "none: pose_gt and /tf are the log's odometry", "notes": " | ".join(log.notes)})
        out.calibration(K, cfg.width, cfg.height)
        t0 = int(log.t_ns[0])
        prev = None
        for i in range(n):
            t = int(log.t_ns[i]) - t0  # the DB's clock starts at its first frame, as a simulated one
            x, y, yaw = (float(v) for v in log.odom[i])
            if log.T_base_cam is not None:
                T = pose2d_to_matrix(x, y, yaw) @ log.T_base_cam
            else:
                T = camera_pose(x, y, yaw, cfg.cam_height)
            rgb = resize_rgb(log.rgb[i], cfg.width, cfg.height)
            dt = 0.0 if prev is None else (t - prev[0]) * 1e-9
            v = 0.0 if prev is None or dt <= 0 else float(np.hypot(x - prev[1], y - prev[2]) / dt)
            wz = 0.0 if prev is None or dt <= 0 else float(np.angle(np.exp(1j * (yaw - prev[3]))) / dt)
            prev = (t, x, y, yaw)
            out.frame(t, i, rgb, T, (x, y, yaw), (x, y, yaw), v, wz)
            advance()
    ctx.log(f"log {cfg.log} ({log.kind}): {n} frames from '{log.image_topic}', intrinsics from "
            f"'{log.camera_info_topic}', odometry from '{log.odom_topic}'")

