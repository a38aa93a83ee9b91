"""``explore``: drive the robot through the scene and record the image DB (one frame every 0.5 s).

``mode=frontier`` (default) is frontier exploration, the image DB of the paper. ``mode=goals`` records goal
drives instead (:mod:`pipeline.sim.drives`: independent shortest-path drives from random poses to random goals,
numbered in ``RobotState.segment``), the VNM's training data in which the goal decides the motion.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

from pipeline.config import check_range
from pipeline.core.stage import Dep, StageContext, stage
from pipeline.geometry import pose2d_to_matrix
from pipeline.io import messages as fx
from pipeline.io.mcap_io import seconds_to_ns, timestamp, timestamp_ns
from pipeline.io.schemas import pb
from pipeline.stages.common import CameraFields, load_scene, scene_grid

EXPLORE_TOPICS = {
    "/camera/image": "foxglove.CompressedImage",
    "/camera/calibration": "foxglove.CameraCalibration",
    "/tf": "foxglove.FrameTransform",
    "/odom": "foxglove.Odometry",
    "/robot": "gsplatvnm.RobotState",
}


@dataclass(frozen=True)
class ExploreStageConfig(CameraFields):
    """Args:
    db_size: images to record (one per 0.5 s robot step).
    seed: start pose, odometry noise and exploration choices.
    robot_radius: robot radius (m).
    odom_noise_v, odom_noise_w: multiplicative wheel-odometry noise (std per step).
    image_format: jpeg (quality 95) or png.
    depth: also record metric depth (RawImage 32FC1, for evaluation and the golden dataset).
    initial_spin: start with a small circle to look around (tiny DBs for SfM are better without it).
    mode: frontier (exploration) or goals (goal drives for VNM training).
    goal_min_m, goal_max_m: geodesic length range of a goal drive (mode=goals).
    """

    db_size: int = 300
    seed: int = 0
    robot_radius: float = 0.18
    grid_resolution: float = 0.05
    odom_noise_v: float = 0.02
    odom_noise_w: float = 0.02
    image_format: Literal["jpeg", "png"] = "jpeg"
    depth: bool = False
    initial_spin: bool = True
    mode: Literal["frontier", "goals"] = "frontier"
    goal_min_m: float = 1.5
    goal_max_m: float = 6.0

    def __post_init__(self) -> None:
        check_range("explore", "db_size", self.db_size, 1, 100_000)
        check_range("explore", "goal_min_m", self.goal_min_m, 0.1, 1000.0)
        check_range("explore", "goal_max_m", self.goal_max_m, self.goal_min_m + 0.1, 1000.0)
        check_range("explore", "odom_noise_v", self.odom_noise_v, 0.0, 1.0)
        check_range("explore", "odom_noise_w", self.odom_noise_w, 0.0, 1.0)


def _deps(cfg: ExploreStageConfig) -> dict[str, Dep]:
    return {"scene": Dep("scene")}


@stage("explore", config=ExploreStageConfig, deps=_deps, topics=EXPLORE_TOPICS, code=("pipeline.sim",),
       libs=("numpy", "open3d", "pillow"), description="exploration image DB: images, camera, poses, odometry")
def explore_stage(ctx: StageContext, cfg: ExploreStageConfig) -> None:
    from pipeline.sim.drives import DriveConfig, goal_drives
    from pipeline.sim.explore import ExploreConfig, explore
    from pipeline.sim.render import Renderer
    from pipeline.sim.robot import RobotConfig

    scene = load_scene(ctx.input("scene"))
    cam = cfg.camera()
    renderer = Renderer(scene, cam)
    robot = RobotConfig(radius=cfg.robot_radius, odom_noise_v=cfg.odom_noise_v, odom_noise_w=cfg.odom_noise_w)
    grid = scene_grid(scene, cfg.robot_radius, cfg.grid_resolution)
    K = renderer.K
    encode = fx.encode_png if cfg.image_format == "png" else fx.encode_jpeg
    with ctx.writer() as w, ctx.progress(cfg.db_size, "explore") as advance:
        w.write("/camera/calibration", fx.camera_calibration(K, cam.width, cam.height, 0, "camera"), 0)
        if cfg.mode == "goals":
            dcfg = DriveConfig(num_frames=cfg.db_size, seed=cfg.seed, min_goal_m=cfg.goal_min_m,
                               max_goal_m=cfg.goal_max_m)
            frames = goal_drives(scene, renderer, robot, grid, dcfg)
        else:
            frames = explore(scene, renderer, robot, grid,
                             ExploreConfig(db_size=cfg.db_size, seed=cfg.seed, initial_spin=cfg.initial_spin))
        for fr in frames:
            t = seconds_to_ns(fr.t)
            if fr.index == 0 and not np.isfinite(fr.depth[: fr.depth.shape[0] // 2]).any():
                ctx.log(f"warning: scene {scene.name}: no wall in the first frame (nothing above the horizon is "
                        "hit: the camera is above the scene; for a mesh check scene.up_axis / scene.floor_z)")
            w.write("/camera/image", fx.compressed_image(encode(fr.rgb), cfg.image_format, t, "camera"), t)
            if cfg.depth:
                w.write("/camera/depth", fx.raw_depth(fr.depth, t, "camera"), t)
            w.write("/tf", fx.frame_transform(fr.T_world_cam, t, "world", "camera"), t)
            ox, oy, oyaw = fr.odom
            w.write("/odom", Odometry(timestamp=timestamp(t), frame_id="odom", body_frame_id="base_link",
                                      pose=fx.pose_in_frame(pose2d_to_matrix(ox, oy, oyaw), t, "odom").pose,
                                      linear_velocity=Vector3(x=fr.cmd[0]), angular_velocity=Vector3(z=fr.cmd[1])), t)
            gx, gy, gyaw = fr.pose_gt
            w.write("/robot", pb.RobotState(timestamp=timestamp(t), step=fr.index,
                                            pose_gt=pb.Pose2D(x=gx, y=gy, yaw=gyaw),
                                            odom=pb.Pose2D(x=ox, y=oy, yaw=oyaw), v=fr.cmd[0], w=fr.cmd[1],
                                            segment=fr.segment), t)
            advance()


def read_explore(reader, with_images: bool = True):  # type: ignore[no-untyped-def]
    """Decode an explore artefact: images (N,H,W,3) uint8, T_world_cam (N,4,4), odom (N,3), pose_gt (N,3), K.

    Returns:
        dict with keys ``rgb`` (or None), ``T_world_cam``, ``odom``, ``pose_gt``, ``segment`` (N,) (the
        continuous-motion segment of each frame), ``t_ns``, ``K``, ``width``, ``height``.
    """
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    cal = reader.first("/camera/calibration", CameraCalibration)
    tfs = reader.read_all("/tf", FrameTransform)
    states = reader.read_all("/robot", pb.RobotState)
    rgb = None
    if with_images:
        rgb = np.stack([fx.decode_image(m, f"{reader.path}: topic '/camera/image'")
                        for _, m in reader.messages("/camera/image")])
    return {
        "rgb": rgb,
        "T_world_cam": np.stack([fx.frame_transform_to_matrix(m) for m in tfs]),
        "odom": np.array([[s.odom.x, s.odom.y, s.odom.yaw] for s in states]),
        "pose_gt": np.array([[s.pose_gt.x, s.pose_gt.y, s.pose_gt.yaw] for s in states]),
        "segment": np.array([s.segment for s in states], dtype=np.int64),
        "t_ns": np.array([timestamp_ns(m.timestamp) for m in tfs], dtype=np.int64),
        "K": fx.calibration_to_K(cal),
        "width": int(cal.width),
        "height": int(cal.height),
    }
