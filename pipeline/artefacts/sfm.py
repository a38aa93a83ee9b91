"""The ``sfm`` artefact: COLMAP camera poses and sparse points, the Sim(3) to metres and the quality summary.

Topics: ``/sfm/poses`` (PoseInFrame ``T_sfm_cam``, stamped with the DB frame's time), ``/sfm/points``,
``/camera/calibration`` (the model's intrinsics), ``/sfm/stats`` (SfmStats: counts, reprojection error, the
odometry Sim(3) ``metric_from_sfm`` and, for evaluation only, the Sim(3) fitted to ground truth). Sidecars: the
COLMAP binary model (``colmap/cameras.bin`` ...).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from numpy.typing import NDArray

from pipeline.artefacts import camera
from pipeline.artefacts.camera import read_calibration, write_calibration
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, McapWriter, timestamp_ns
from pipeline.io.schemas import pb

TOPICS = {
    "/sfm/poses": "foxglove.PoseInFrame",
    "/sfm/points": "foxglove.PointCloud",
    camera.TOPIC: camera.SCHEMA,
    "/sfm/stats": "gsplatvnm.SfmStats",
}
COLMAP_FILES = ("cameras.bin", "images.bin", "points3D.bin")


@dataclass(frozen=True)
class SfmModel:
    """A decoded sfm artefact.

    Attributes:
        poses: ``{t_ns: T_sfm_cam (4, 4)}`` of the registered DB frames.
        xyz: (P, 3) float32 sparse points (SfM frame); rgb: (P, 3) uint8 their colours (or None).
        K: (3, 3) intrinsics of the model's camera; width, height: its image size.
        sim3: (4, 4) ``metric_from_sfm`` Sim(3), from odometry.
        gt_sim3: (4, 4) ``world_from_sfm`` Sim(3) fitted to ground truth (evaluation only).
        scale: the odometry scale (metres per SfM unit).
        stats: the SfmStats message.
    """

    poses: dict[int, NDArray[np.float64]]
    xyz: NDArray[np.float32]
    rgb: NDArray[np.uint8] | None
    K: NDArray[np.float64]
    width: int
    height: int
    sim3: NDArray[np.float64]
    gt_sim3: NDArray[np.float64]
    scale: float
    stats: pb.SfmStats


def write_sfm(w: McapWriter, colmap_dir: Path, stats: pb.SfmStats, K: NDArray[np.float64], width: int, height: int,
              poses: Iterable[tuple[int, NDArray[np.float64]]], xyz: NDArray[np.floating],
              rgb: NDArray[np.uint8] | None) -> None:
    """An sfm artefact: the COLMAP model files in ``colmap_dir`` as sidecars (``colmap/<name>``), the stats, the
    model camera's intrinsics, the registered poses ``(t_ns, T_sfm_cam)`` in DB order and the sparse points."""
    for f in COLMAP_FILES:
        w.add_sidecar(f"colmap/{f}", colmap_dir / f)
    w.write("/sfm/stats", stats, 0)
    write_calibration(w, K, width, height)
    for t, T in poses:
        w.write("/sfm/poses", fx.pose_in_frame(T, t, "sfm"), t)
    w.write("/sfm/points", fx.point_cloud(xyz, rgb, 0, "sfm"), 0)


def read_sfm(reader: McapReader) -> SfmModel:
    """Decode an open sfm artefact."""
    stats = reader.first("/sfm/stats", pb.SfmStats)
    poses = {timestamp_ns(m.timestamp): fx.pose_to_matrix(m.pose)
             for m in reader.read_all("/sfm/poses", PoseInFrame)}
    xyz, rgb = fx.point_cloud_to_numpy(reader.first("/sfm/points", PointCloud))
    sim, gt = np.eye(4), np.eye(4)
    sim[:3, :4] = np.asarray(stats.sim3_rowmajor_3x4, dtype=np.float64).reshape(3, 4)
    gt[:3, :4] = np.asarray(stats.gt_sim3_rowmajor_3x4, dtype=np.float64).reshape(3, 4)
    K, width, height = read_calibration(reader)
    return SfmModel(poses=poses, xyz=xyz, rgb=rgb, K=K, width=width, height=height, sim3=sim, gt_sim3=gt,
                    scale=float(stats.scale), stats=stats)


def world_from_splat(reader: McapReader) -> NDArray[np.float64]:
    """Similarity (4, 4) from the splat's metric frame to the simulator's world, fitted to ground truth.

    For evaluation only (PE-SR, pose errors, world-frame target poses): the navigation itself never sees it.
    """
    sf = read_sfm(reader)
    return sf.gt_sim3 @ np.linalg.inv(sf.sim3)
