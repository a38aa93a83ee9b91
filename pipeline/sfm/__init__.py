"""Structure from motion with pycolmap: poses, sparse points, metric scale and gravity from odometry.

Public entry point: :func:`run_sfm` with an :class:`SfmConfig`; evaluation against ground truth (tests and
benchmarks only) in :mod:`pipeline.sfm.evaluate`.
"""

from __future__ import annotations

from pipeline.sfm.align import OdomAlignment, align_to_odometry, local_odometry_outliers, odom_camera_centres
from pipeline.sfm.config import SfmConfig
from pipeline.sfm.errors import (
    SfmConfigError,
    SfmError,
    SfmGateError,
    SfmGateWarning,
    SfmInputError,
    SfmNoModelError,
    SfmOdometryError,
    SfmWorkerError,
)
from pipeline.sfm.evaluate import PoseEvaluation, evaluate_poses, gravity_error_deg, scale_error
from pipeline.sfm.pairs import odometry_pairs, sequential_pairs
from pipeline.sfm.run import (
    SfmCamera,
    SfmModel,
    SfmResult,
    SfmStats,
    check_gates,
    find_odometry_outliers,
    read_model,
    run_sfm,
)
from pipeline.sfm.sim3 import Sim3, ransac_sim3, umeyama

__all__ = [
    "OdomAlignment",
    "PoseEvaluation",
    "SfmCamera",
    "SfmConfig",
    "SfmConfigError",
    "SfmError",
    "SfmGateError",
    "SfmGateWarning",
    "SfmInputError",
    "SfmModel",
    "SfmNoModelError",
    "SfmOdometryError",
    "SfmResult",
    "SfmStats",
    "SfmWorkerError",
    "Sim3",
    "align_to_odometry",
    "check_gates",
    "evaluate_poses",
    "find_odometry_outliers",
    "gravity_error_deg",
    "local_odometry_outliers",
    "odom_camera_centres",
    "odometry_pairs",
    "ransac_sim3",
    "read_model",
    "run_sfm",
    "scale_error",
    "sequential_pairs",
    "umeyama",
]
