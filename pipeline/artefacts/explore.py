"""The ``explore`` artefact: the exploration image DB (one frame every 0.5 s), simulated or from a robot log.

Topics: ``/camera/image`` (CompressedImage), ``/camera/calibration`` (the intrinsics, once), ``/tf`` (the true
``T_world_cam``, or the odometry's for a log), ``/odom`` (wheel odometry), ``/robot`` (RobotState: true and odometry
planar poses, the command and the continuous-motion segment); ``/camera/depth`` (RawImage 32FC1) when recorded.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from numpy.typing import NDArray

from pipeline.artefacts import camera
from pipeline.artefacts.camera import read_calibration, write_calibration
from pipeline.geometry import pose2d_to_matrix
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, McapWriter, timestamp, timestamp_ns
from pipeline.io.schemas import pb

TOPICS = {
    "/camera/image": "foxglove.CompressedImage",
    camera.TOPIC: camera.SCHEMA,
    "/tf": "foxglove.FrameTransform",
    "/odom": "foxglove.Odometry",
    "/robot": "gsplatvnm.RobotState",
}
LOG_METADATA = "gsplatvnm.log"  # present when the DB came from a recorded robot log (no ground truth)


@dataclass(frozen=True)
class ExploreDB:
    """A decoded explore artefact (N frames).

    Attributes:
        rgb: (N, H, W, 3) uint8 images, or None when read without images.
        T_world_cam: (N, 4, 4) camera poses (ground truth; a log's odometry).
        odom: (N, 3) odometry planar poses (x, y, yaw).
        pose_gt: (N, 3) true planar poses.
        segment: (N,) the continuous-motion segment of each frame.
        t_ns: (N,) timestamps (ns).
        K: (3, 3) intrinsics.
        width, height: image size.
    """

    rgb: NDArray[np.uint8] | None
    T_world_cam: NDArray[np.float64]
    odom: NDArray[np.float64]
    pose_gt: NDArray[np.float64]
    segment: NDArray[np.int64]
    t_ns: NDArray[np.int64]
    K: NDArray[np.float64]
    width: int
    height: int

    @property
    def images(self) -> NDArray[np.uint8]:
        """The images (raises ValueError when the DB was read with ``with_images=False``)."""
        if self.rgb is None:
            raise ValueError("explore DB read without images")
        return self.rgb


def read_explore(reader: McapReader, with_images: bool = True) -> ExploreDB:
    """Decode an open explore artefact (images only when ``with_images``)."""
    K, width, height = read_calibration(reader)
    tfs = reader.read_all("/tf", FrameTransform)
    states = reader.read_all("/robot", pb.RobotState)
    rgb = None
    if with_images:
        rgb = np.stack([fx.decode_image(m, f"{reader.path}: topic '/camera/image'")
                        for _, m in reader.messages("/camera/image")])
    return ExploreDB(
        rgb=rgb,
        T_world_cam=np.stack([fx.frame_transform_to_matrix(m) for m in tfs]),
        odom=np.array([[s.odom.x, s.odom.y, s.odom.yaw] for s in states]),
        pose_gt=np.array([[s.pose_gt.x, s.pose_gt.y, s.pose_gt.yaw] for s in states]),
        segment=np.array([s.segment for s in states], dtype=np.int64),
        t_ns=np.array([timestamp_ns(m.timestamp) for m in tfs], dtype=np.int64),
        K=K,
        width=width,
        height=height,
    )


def is_log(reader: McapReader) -> bool:
    """True when the DB came from a recorded robot log (its "truth" is the robot's odometry)."""
    return LOG_METADATA in reader.metadata()


class ExploreWriter:
    """Writes the explore topics frame by frame into an open :class:`McapWriter`.

    Args:
        w: the artefact's writer.
        image_format: ``jpeg`` (quality 95) or ``png``.
    """

    def __init__(self, w: McapWriter, image_format: Literal["jpeg", "png"]) -> None:
        self.w = w
        self.image_format = image_format
        self._encode = fx.encode_png if image_format == "png" else fx.encode_jpeg

    def calibration(self, K: NDArray[np.float64], width: int, height: int) -> None:
        """The intrinsics (written once, at t = 0)."""
        write_calibration(self.w, K, width, height)

    def frame(self, t: int, index: int, rgb: NDArray[np.uint8], T_world_cam: NDArray[np.float64],
              odom: tuple[float, float, float], pose_gt: tuple[float, float, float], v: float, w: float,
              segment: int = 0, depth: NDArray[np.float32] | None = None) -> None:
        """One frame at ``t`` ns: image (and depth), camera pose, odometry and robot state."""
        wr = self.w
        wr.write("/camera/image", fx.compressed_image(self._encode(rgb), self.image_format, t, "camera"), t)
        if depth is not None:
            wr.write("/camera/depth", fx.raw_depth(depth, t, "camera"), t)
        wr.write("/tf", fx.frame_transform(T_world_cam, t, "world", "camera"), t)
        ox, oy, oyaw = odom
        wr.write("/odom", Odometry(timestamp=timestamp(t), frame_id="odom", body_frame_id="base_link",
                                   pose=fx.pose_in_frame(pose2d_to_matrix(ox, oy, oyaw), t, "odom").pose,
                                   linear_velocity=Vector3(x=v), angular_velocity=Vector3(z=w)), t)
        gx, gy, gyaw = pose_gt
        wr.write("/robot", pb.RobotState(timestamp=timestamp(t), step=index, pose_gt=pb.Pose2D(x=gx, y=gy, yaw=gyaw),
                                         odom=pb.Pose2D(x=ox, y=oy, yaw=oyaw), v=v, w=w, segment=segment), t)
