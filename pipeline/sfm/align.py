"""Metric scale and gravity from wheel odometry: the Sim(3) from the SfM frame to the odometry frame.

Planar odometry ``(x, y, yaw)`` plus the known camera height (and forward offset) gives a 3D camera centre
per image in the odometry frame (z up, metres). The SfM camera centres of the registered images are aligned
to them robustly (RANSAC + Umeyama refit on inliers), because odometry drifts. The odometry frame is z-up, so
the rotation of the Sim(3) also fixes gravity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.geometry import camera_pose, wrap_angle
from pipeline.sfm.errors import SfmOdometryError
from pipeline.sfm.sim3 import Sim3, ransac_sim3

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class OdomAlignment:
    """SfM -> odometry Sim(3) and how well the reconstruction agrees with odometry.

    Attributes:
        sim: ``odom_from_sfm`` similarity; ``sim.scale`` is metres per SfM unit.
        num_used: registered images with odometry used in the fit.
        inlier_fraction: fraction of them within the RANSAC threshold.
        rmse_m: RMSE of all used camera centres after the transform (m).
        inlier_rmse_m: RMSE over inliers only (m).
        extent_m: bounding-box diagonal of the odometry camera centres (m).
        rmse_frac: ``rmse_m / extent_m``.
        gravity_sfm: (3,) unit gravity direction (world -z) expressed in the SfM frame.
        heading_residual_deg: median |heading of the aligned SfM camera - odometry heading|.
        tilt_residual_deg: median angle between the aligned SfM camera's down axis and the one expected
            from the configured camera pitch (a gravity consistency check independent of the positions).
    """

    sim: Sim3
    num_used: int
    inlier_fraction: float
    rmse_m: float
    inlier_rmse_m: float
    extent_m: float
    rmse_frac: float
    gravity_sfm: F64
    heading_residual_deg: float
    tilt_residual_deg: float


def odom_camera_centres(odom: F64, cam_height_m: float, cam_forward_m: float = 0.0) -> F64:
    """3D optical centres in the odometry frame from planar odometry.

    Args:
        odom: (N, 3) ``(x, y, yaw)``.
        cam_height_m: optical centre height (m).
        cam_forward_m: optical centre offset ahead of the robot centre (m).

    Returns:
        (N, 3) float64 centres.
    """
    odom = np.asarray(odom, dtype=np.float64)
    c = np.empty((odom.shape[0], 3))
    c[:, 0] = odom[:, 0] + cam_forward_m * np.cos(odom[:, 2])
    c[:, 1] = odom[:, 1] + cam_forward_m * np.sin(odom[:, 2])
    c[:, 2] = cam_height_m
    return c


def align_to_odometry(
    T_sfm_cam: F64,
    odom: F64,
    cam_height_m: float,
    cam_forward_m: float,
    cam_pitch_deg: float,
    inlier_m: float,
    iterations: int,
    seed: int,
) -> OdomAlignment:
    """Estimate the SfM -> odometry Sim(3) from camera centres (no ground truth).

    Args:
        T_sfm_cam: (N, 4, 4) camera-to-SfM poses of the registered images.
        odom: (N, 3) odometry ``(x, y, yaw)`` of the same images, same order.
        cam_height_m: camera height (m).
        cam_forward_m: camera forward offset (m).
        cam_pitch_deg: downward camera pitch (deg), only for the residuals.
        inlier_m: RANSAC inlier threshold (m).
        iterations: RANSAC iterations.
        seed: RANSAC seed.

    Returns:
        The :class:`OdomAlignment`.

    Raises:
        SfmOdometryError: fewer than 3 images, a (nearly) collinear trajectory (gravity unobservable), or
            no consistent transform.
    """
    T_sfm_cam = np.asarray(T_sfm_cam, dtype=np.float64)
    odom = np.asarray(odom, dtype=np.float64)
    n = odom.shape[0]
    if n < 3:
        raise SfmOdometryError(f"odometry alignment needs >= 3 registered images with odometry, got {n}")
    tgt = odom_camera_centres(odom, cam_height_m, cam_forward_m)
    src = T_sfm_cam[:, :3, 3]
    sv = np.linalg.svd(tgt[:, :2] - tgt[:, :2].mean(0), compute_uv=False)
    if sv[0] <= 1e-9 or sv[1] / sv[0] < 0.02:
        raise SfmOdometryError(
            "odometry trajectory is (nearly) a point or a straight line: rotation about it and gravity are "
            f"unobservable (singular values {sv[0]:.3g}, {sv[1]:.3g})"
        )
    try:
        sim, inliers = ransac_sim3(src, tgt, inlier_m, iterations, np.random.default_rng(seed))
    except ValueError as e:
        raise SfmOdometryError(f"odometry alignment failed: {e}") from e
    res = np.linalg.norm(sim.apply_points(src) - tgt, axis=1)
    rmse = float(np.sqrt(np.mean(res**2)))
    inlier_rmse = float(np.sqrt(np.mean(res[inliers] ** 2)))
    extent = float(np.linalg.norm(tgt.max(0) - tgt.min(0)))
    # Orientation residuals: aligned camera rotations vs the ones odometry + mounting predict.
    head_res, tilt_res = [], []
    for k in range(n):
        R_al = sim.R @ T_sfm_cam[k, :3, :3]
        x, y, yaw = odom[k]
        R_exp = camera_pose(x, y, yaw, cam_height_m, math.radians(cam_pitch_deg))[:3, :3]
        fwd = R_al[:, 2]
        head_res.append(abs(float(wrap_angle(math.atan2(fwd[1], fwd[0]) - odom[k, 2]))))
        tilt_res.append(math.acos(min(1.0, max(-1.0, float(R_al[:, 1] @ R_exp[:, 1])))))
    gravity = sim.R.T @ np.array([0.0, 0.0, -1.0])
    return OdomAlignment(
        sim=sim,
        num_used=n,
        inlier_fraction=float(inliers.mean()),
        rmse_m=rmse,
        inlier_rmse_m=inlier_rmse,
        extent_m=extent,
        rmse_frac=rmse / extent if extent > 0 else math.inf,
        gravity_sfm=gravity / np.linalg.norm(gravity),
        heading_residual_deg=math.degrees(float(np.median(head_res))),
        tilt_residual_deg=math.degrees(float(np.median(tilt_res))),
    )


def local_odometry_outliers(
    T_sfm_cam: F64,
    odom: F64,
    sim: Sim3,
    cam_height_m: float,
    cam_forward_m: float,
    window: int,
    max_offset_m: float,
    max_heading_deg: float,
) -> NDArray[np.bool_]:
    """Images whose aligned SfM pose disagrees with odometry *locally* (robust to odometry drift).

    After the global Sim(3), each image's offset ``e_i`` = aligned SfM centre - odometry centre and heading
    offset ``h_i`` drift slowly along the trajectory. An image is an outlier when ``e_i`` differs from the
    median offset of its ``window`` temporal neighbours on each side by more than ``max_offset_m``, or
    ``h_i`` from their median by more than ``max_heading_deg`` (a mis-registered image, e.g. a frame of a
    turn in place that PnP placed metres away).

    Args:
        T_sfm_cam: (N, 4, 4) registered poses in the SfM frame, in time order.
        odom: (N, 3) their odometry ``(x, y, yaw)``.
        sim: ``odom_from_sfm`` from :func:`align_to_odometry`.
        cam_height_m: camera height (m).
        cam_forward_m: camera forward offset (m).
        window: neighbours per side.
        max_offset_m: local position tolerance (m).
        max_heading_deg: local heading tolerance (deg).

    Returns:
        (N,) bool mask, True = outlier.
    """
    T_sfm_cam = np.asarray(T_sfm_cam, dtype=np.float64)
    n = T_sfm_cam.shape[0]
    tgt = odom_camera_centres(odom, cam_height_m, cam_forward_m)
    e = sim.apply_points(T_sfm_cam[:, :3, 3]) - tgt
    fwd = np.einsum("ij,njk->nik", sim.R, T_sfm_cam[:, :3, :3])[:, :, 2]
    h = np.asarray(wrap_angle(np.arctan2(fwd[:, 1], fwd[:, 0]) - odom[:, 2]), dtype=np.float64)
    out = np.zeros(n, dtype=bool)
    for i in range(n):
        nb = [j for j in range(max(0, i - window), min(n, i + window + 1)) if j != i]
        if not nb:
            continue
        de = np.linalg.norm(e[i] - np.median(e[nb], axis=0))
        # Median of angles via the circular mean of the neighbours' offsets (they are small and coherent).
        ref = math.atan2(float(np.median(np.sin(h[nb]))), float(np.median(np.cos(h[nb]))))
        dh = abs(float(wrap_angle(float(h[i]) - ref)))
        out[i] = de > max_offset_m or math.degrees(dh) > max_heading_deg
    return out
