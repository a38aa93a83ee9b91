"""Unit tests of the SfM library's math: Sim(3) fits, pair selection, odometry alignment, evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.geometry import camera_pose, rotz
from pipeline.sfm import (
    SfmConfig,
    SfmConfigError,
    SfmOdometryError,
    Sim3,
    align_to_odometry,
    evaluate_poses,
    gravity_error_deg,
    odometry_pairs,
    ransac_sim3,
    scale_error,
    sequential_pairs,
    umeyama,
)
from pipeline.sfm.run import SfmCamera, SfmModel, check_gates
from pipeline.sfm.sim3 import rotation_angle_deg


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def test_umeyama_recovers_known_similarity() -> None:
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    true = Sim3(scale=2.5, R=_random_rotation(rng), t=np.array([1.0, -2.0, 0.5]))
    est = umeyama(src, true.apply_points(src))
    assert est.scale == pytest.approx(2.5, rel=1e-9)
    assert np.allclose(est.R, true.R, atol=1e-9)
    assert np.allclose(est.t, true.t, atol=1e-9)
    assert np.linalg.det(est.R) == pytest.approx(1.0)


def test_umeyama_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="need >= 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="must both be"):
        umeyama(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="coincide"):
        umeyama(np.ones((4, 3)), np.zeros((4, 3)))


def test_ransac_sim3_ignores_outliers() -> None:
    rng = np.random.default_rng(2)
    src = rng.uniform(-3, 3, size=(50, 3))
    true = Sim3(scale=0.7, R=_random_rotation(rng), t=np.array([0.3, 0.2, -1.0]))
    tgt = true.apply_points(src) + rng.normal(scale=0.005, size=(50, 3))
    bad = rng.choice(50, size=15, replace=False)
    tgt[bad] += rng.uniform(1.0, 3.0, size=(15, 3))
    plain = umeyama(src, tgt)
    est, inliers = ransac_sim3(src, tgt, 0.05, 300, np.random.default_rng(0))
    assert abs(plain.scale - 0.7) > 0.01  # the outliers do bias a plain fit
    assert est.scale == pytest.approx(0.7, rel=5e-3)
    assert rotation_angle_deg(est.R.T @ true.R) < 0.5
    expected = np.ones(50, dtype=bool)
    expected[bad] = False
    assert np.array_equal(inliers, expected)


def test_sim3_apply_pose_is_consistent_with_points() -> None:
    rng = np.random.default_rng(3)
    sim = Sim3(scale=3.0, R=_random_rotation(rng), t=np.array([1.0, 2.0, 3.0]))
    T = camera_pose(0.5, -0.2, 0.3, 0.4)
    p_cam = np.array([0.1, -0.2, 2.0])
    p_src = T[:3, :3] @ p_cam + T[:3, 3]
    T2 = sim.apply_pose(T)
    # The mapped pose sees the mapped point at the same bearing, scaled depth.
    p_cam2 = T2[:3, :3].T @ (sim.apply_points(p_src[None])[0] - T2[:3, 3])
    assert np.allclose(p_cam2, 3.0 * p_cam)
    assert np.allclose(sim.matrix()[:3, :3], 3.0 * sim.R)


def test_sequential_pairs() -> None:
    p = sequential_pairs(5, 2)
    assert p.tolist() == [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3], [2, 4], [3, 4]]


def test_odometry_pairs_adds_revisits_with_similar_heading_only() -> None:
    # 0..9 drive +x along y=0; 10..19 drive back along y=0.2 (opposite heading); 20..29 again +x at y=0.1.
    odom = np.zeros((30, 3))
    odom[:10, 0] = np.arange(10) * 0.3
    odom[10:20, 0] = 2.7 - np.arange(10) * 0.3
    odom[10:20, 1] = 0.2
    odom[10:20, 2] = math.pi
    odom[20:, 0] = np.arange(10) * 0.3
    odom[20:, 1] = 0.1
    pairs = {tuple(p) for p in odometry_pairs(odom, 2, 0.5, 60.0, 10, lookahead_m=0.0).tolist()}
    assert (0, 1) in pairs and (0, 2) in pairs  # sequential
    assert (3, 23) in pairs  # revisit, same heading, 0.1 m apart
    assert (3, 16) not in pairs  # same place but opposite heading
    assert (0, 29) not in pairs  # same heading but 2.7 m apart
    assert all(i < j for i, j in pairs)
    capped = odometry_pairs(odom, 1, 5.0, 180.0, 1, lookahead_m=0.0)
    # With one proximity neighbour per image at most 2 * 30 + 29 pairs can exist.
    assert len(capped) <= 2 * 30 + 29
    with pytest.raises(ValueError, match="odom"):
        odometry_pairs(np.zeros((4, 2)), 1, 1.0, 90.0, 5)


def test_config_validation_names_field() -> None:
    with pytest.raises(SfmConfigError, match="camera_model"):
        SfmConfig(camera_model="FISHEYE")
    with pytest.raises(SfmConfigError, match="pairing"):
        SfmConfig(pairing="vocab_tree")
    with pytest.raises(SfmConfigError, match="min_registered_fraction"):
        SfmConfig(min_registered_fraction=1.5)
    with pytest.raises(SfmConfigError, match="num_threads"):
        SfmConfig(num_threads=0)
    cfg = SfmConfig(auto_exhaustive_max=300)
    assert cfg.resolved_pairing(300, True) == "exhaustive"
    assert cfg.resolved_pairing(301, True) == "sequential+odometry"
    assert cfg.resolved_pairing(301, False) == "sequential"


def _loop_truth(n: int) -> tuple[np.ndarray, list[np.ndarray]]:
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    odom = np.stack([2.0 + 1.2 * np.cos(a), 1.0 + 0.8 * np.sin(a), a + math.pi / 2], axis=1)
    return odom, [camera_pose(x, y, yaw, 0.4) for x, y, yaw in odom]


def test_align_to_odometry_recovers_scale_and_gravity() -> None:
    rng = np.random.default_rng(4)
    odom, T_world = _loop_truth(40)
    # An arbitrary SfM frame: world = sim(sfm), so sfm poses = sim^-1 applied to the world poses.
    R = _random_rotation(rng)
    sfm_from_world = Sim3(scale=1.0 / 0.25, R=R, t=np.array([3.0, -1.0, 2.0]))
    T_sfm = np.stack([sfm_from_world.apply_pose(T) for T in T_world])
    noisy = odom + np.concatenate([rng.normal(scale=0.01, size=(40, 2)), np.zeros((40, 1))], axis=1)
    noisy[5, :2] += 1.0  # one gross odometry outlier
    al = align_to_odometry(T_sfm, noisy, 0.4, 0.0, 0.0, inlier_m=0.1, iterations=200, seed=0)
    assert scale_error(al.sim.scale, 0.25) < 0.01
    assert al.inlier_fraction == pytest.approx(39 / 40)
    assert al.inlier_rmse_m < 0.03
    assert al.rmse_m > al.inlier_rmse_m  # the outlier is in the all-images RMSE
    g_true = R @ np.array([0.0, 0.0, -1.0])  # world -z expressed in the SfM frame
    assert math.degrees(math.acos(np.clip(al.gravity_sfm @ g_true, -1, 1))) < 1.0
    assert al.heading_residual_deg < 1.0 and al.tilt_residual_deg < 1.0


def test_align_to_odometry_rejects_straight_line() -> None:
    odom = np.stack([np.linspace(0, 3, 10), np.zeros(10), np.zeros(10)], axis=1)
    T = np.stack([camera_pose(x, y, yaw, 0.4) for x, y, yaw in odom])
    with pytest.raises(SfmOdometryError, match="straight line"):
        align_to_odometry(T, odom, 0.4, 0.0, 0.0, 0.1, 100, 0)
    with pytest.raises(SfmOdometryError, match=">= 3"):
        align_to_odometry(T[:2], odom[:2], 0.4, 0.0, 0.0, 0.1, 100, 0)


def test_evaluate_poses_detects_errors() -> None:
    rng = np.random.default_rng(5)
    _, T_world = _loop_truth(20)
    names = [f"i{k}" for k in range(20)]
    sim = Sim3(scale=0.5, R=_random_rotation(rng), t=np.array([0.0, 1.0, 0.0]))
    est = {n: sim.apply_pose(T) for n, T in zip(names, T_world, strict=True)}
    gt = dict(zip(names, T_world, strict=True))
    ev = evaluate_poses(est, gt)
    assert ev.num_images == 20 and ev.ate_rmse_m < 1e-9 and ev.rot_err_max_deg < 1e-5
    assert ev.sim.scale == pytest.approx(2.0)
    assert gravity_error_deg(ev.sim.R.T @ np.array([0.0, 0.0, -1.0]), ev.sim) < 1e-6
    bad = dict(est)
    T = bad["i3"].copy()
    T[:3, :3] = T[:3, :3] @ rotz(0.1)
    T[:3, 3] += 0.2
    bad["i3"] = T
    ev2 = evaluate_poses(bad, gt)
    assert ev2.ate_max_m > 0.2 and ev2.rot_err_max_deg > 5.0
    with pytest.raises(ValueError, match=">= 3"):
        evaluate_poses({"a": T}, gt)
    assert scale_error(1.05, 1.0) == pytest.approx(0.05)


def test_local_outliers_flag_misregistered_images_not_drift() -> None:
    from pipeline.sfm import local_odometry_outliers

    n = 60
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    truth = np.stack([3.0 * np.cos(a), 2.0 * np.sin(a), a + math.pi / 2], axis=1)
    T = np.stack([camera_pose(x, y, yaw, 0.4) for x, y, yaw in truth])
    # Odometry drifts smoothly by up to 0.5 m and 5 deg (far beyond the local tolerances at the end).
    drift = np.linspace(0, 1, n)[:, None] * np.array([0.5, -0.3, math.radians(5)])
    odom = truth + drift
    T_bad = T.copy()
    T_bad[17, :3, 3] += np.array([2.0, 1.0, 0.0])  # placed 2 m away
    T_bad[40, :3, :3] = rotz(0.5) @ T_bad[40, :3, :3]  # turned by 29 deg
    sim = Sim3(scale=1.0, R=np.eye(3), t=np.zeros(3))
    mask = local_odometry_outliers(T_bad, odom, sim, 0.4, 0.0, 5, 0.3, 10.0)
    assert np.flatnonzero(mask).tolist() == [17, 40]
    assert not local_odometry_outliers(T, odom, sim, 0.4, 0.0, 5, 0.3, 10.0).any()


def _drifting_run(n: int, drift_rad_per_step: float) -> tuple[np.ndarray, np.ndarray]:
    """A long lawn-mower drive (truth) and wheel odometry whose heading drifts (integrated from the truth's
    per-step motion with a constant heading bias)."""
    yaw = np.where((np.arange(n) // 60) % 2 == 0, 0.0, math.pi) + 0.3 * np.sin(np.arange(n) / 9.0)
    step = 0.12
    xy = np.cumsum(np.stack([step * np.cos(yaw), step * np.sin(yaw) + 0.02], axis=1), axis=0)
    truth = np.concatenate([xy, yaw[:, None]], axis=1)
    odom = np.zeros_like(truth)
    for i in range(1, n):
        d = truth[i, :2] - truth[i - 1, :2]
        b = odom[i - 1, 2] - truth[i - 1, 2] + drift_rad_per_step  # accumulated heading error
        c, s = math.cos(b), math.sin(b)
        odom[i, :2] = odom[i - 1, :2] + np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
        odom[i, 2] = truth[i, 2] + b
    return truth, odom


def test_odometry_gate_tolerates_drift_but_not_a_wrong_reconstruction() -> None:
    truth, odom = _drifting_run(1500, 4e-4)
    names = [f"{i:05d}" for i in range(len(truth))]
    poses = {nm: camera_pose(x, y, yaw, 0.4) for nm, (x, y, yaw) in zip(names, truth, strict=True)}
    cam = SfmCamera("PINHOLE", 64, 48, (50.0, 50.0, 32.0, 24.0), np.eye(3))
    empty = np.zeros((0, 3))
    model = SfmModel(poses, empty, np.zeros((0, 3), np.uint8), np.zeros(0, np.int64), np.zeros(0), cam)
    cfg = SfmConfig()
    al, failures = check_gates(model, names, odom, cfg)
    assert al is not None and al.inlier_fraction < cfg.min_odom_inlier_fraction, "odometry did not drift"
    assert failures == [], failures  # the poses are exact: drift alone must not fail the stage
    # 60 % of the images mis-registered 1 m away in random directions (what failed PnP looks like): the global
    # test fails anyway with drifting odometry, and the local one must fail too.
    rng = np.random.default_rng(0)
    bad = dict(poses)
    for i in range(len(names)):
        if i % 5 < 3:
            T = bad[names[i]].copy()
            a = rng.uniform(0, 2 * math.pi)
            T[:3, 3] += np.array([math.cos(a), math.sin(a), 0.0])
            bad[names[i]] = T
    model_bad = SfmModel(bad, empty, np.zeros((0, 3), np.uint8), np.zeros(0, np.int64), np.zeros(0), cam)
    _, failures = check_gates(model_bad, names, odom, cfg)
    assert any("consistent with it locally" in f for f in failures), failures
