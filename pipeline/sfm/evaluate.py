"""Ground-truth evaluation of SfM poses (tests and benchmarks only; stages must not use ground truth)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.sfm.sim3 import Sim3, rotation_angle_deg, umeyama

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class PoseEvaluation:
    """SfM poses vs ground truth after a least-squares Sim(3) of the camera centres.

    Attributes:
        num_images: images present in both pose sets.
        sim: ``gt_from_sfm`` similarity (its scale is the true metres per SfM unit).
        ate_rmse_m: RMSE of the aligned camera centres (m).
        ate_max_m: largest centre error (m).
        rot_err_mean_deg: mean rotation error after alignment (deg).
        rot_err_max_deg: largest rotation error (deg).
    """

    num_images: int
    sim: Sim3
    ate_rmse_m: float
    ate_max_m: float
    rot_err_mean_deg: float
    rot_err_max_deg: float


def evaluate_poses(poses: dict[str, F64], gt: dict[str, F64]) -> PoseEvaluation:
    """ATE and rotation error of SfM poses against ground-truth poses.

    Args:
        poses: name -> (4, 4) ``T_sfm_cam``.
        gt: name -> (4, 4) ground-truth ``T_world_cam``.

    Returns:
        The :class:`PoseEvaluation` over the common names.

    Raises:
        ValueError: fewer than 3 common names.
    """
    names = sorted(set(poses) & set(gt))
    if len(names) < 3:
        raise ValueError(f"evaluate_poses: need >= 3 images in both pose sets, got {len(names)}")
    src = np.stack([poses[n][:3, 3] for n in names])
    tgt = np.stack([gt[n][:3, 3] for n in names])
    sim = umeyama(src, tgt)
    err = np.linalg.norm(sim.apply_points(src) - tgt, axis=1)
    rot = [rotation_angle_deg(gt[n][:3, :3].T @ sim.R @ poses[n][:3, :3]) for n in names]
    return PoseEvaluation(
        num_images=len(names),
        sim=sim,
        ate_rmse_m=float(np.sqrt(np.mean(err**2))),
        ate_max_m=float(err.max()),
        rot_err_mean_deg=float(np.mean(rot)),
        rot_err_max_deg=float(np.max(rot)),
    )


def scale_error(estimated_scale: float, true_scale: float) -> float:
    """Relative error ``|estimated / true - 1|`` of a metres-per-SfM-unit scale.

    Raises:
        ValueError: if ``true_scale`` is not positive.
    """
    if not true_scale > 0:
        raise ValueError(f"scale_error: true_scale={true_scale!r} must be > 0")
    return abs(estimated_scale / true_scale - 1.0)


def gravity_error_deg(gravity_sfm: F64, gt_sim: Sim3) -> float:
    """Angle between an estimated gravity direction (SfM frame) and the true one (world -z mapped to SfM).

    Args:
        gravity_sfm: (3,) estimated unit gravity in the SfM frame.
        gt_sim: ``gt_from_sfm`` from :func:`evaluate_poses`.

    Returns:
        Angle in degrees.
    """
    g_true = gt_sim.R.T @ np.array([0.0, 0.0, -1.0])
    c = float(np.dot(gravity_sfm, g_true) / (np.linalg.norm(gravity_sfm) * np.linalg.norm(g_true)))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))
