"""The camera calibration every image-carrying artefact holds (explore, episodes, sfm, splat, rollout): one
``foxglove.CameraCalibration`` on :data:`TOPIC` at t = 0, frame id ``camera``."""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from numpy.typing import NDArray

from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, McapWriter

TOPIC = "/camera/calibration"
SCHEMA = "foxglove.CameraCalibration"


def write_calibration(w: McapWriter, K: NDArray[np.float64], width: int, height: int) -> None:
    """The pinhole intrinsics ``K`` (3, 3) of ``width`` x ``height`` images."""
    w.write(TOPIC, fx.camera_calibration(K, width, height, 0, "camera"), 0)


def read_calibration(reader: McapReader) -> tuple[NDArray[np.float64], int, int]:
    """``(K (3, 3), width, height)`` of an open artefact."""
    cal = reader.first(TOPIC, CameraCalibration)
    return fx.calibration_to_K(cal), int(cal.width), int(cal.height)
