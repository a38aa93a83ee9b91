"""End-to-end SfM on the simulator's ``tiny`` room, always checked against ground truth.

One exploration of 40 frames at 320x180 (the simulator's default camera) is reconstructed once per module;
smaller runs cover determinism, the registration gate in both modes, featureless input and a worker timeout.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from pipeline.geometry import pose2d_to_matrix
from pipeline.sfm import (
    SfmConfig,
    SfmGateError,
    SfmGateWarning,
    SfmInputError,
    SfmNoModelError,
    SfmResult,
    SfmWorkerError,
    check_gates,
    evaluate_poses,
    gravity_error_deg,
    run_sfm,
    scale_error,
)
from pipeline.sim.explore import ExploreConfig, ExploreFrame, explore
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.render import CameraConfig, Renderer
from pipeline.sim.robot import RobotConfig
from pipeline.sim.scenes import build_scene, scene_extent

N_FRAMES = 40


class _Tiny:
    def __init__(self, frames: list[ExploreFrame], K: np.ndarray, extent: float) -> None:
        self.frames = frames
        self.K = K
        self.extent = extent
        self.names = [f"f{f.index:04d}" for f in frames]
        self.images = [f.rgb for f in frames]
        self.odom = np.array([f.odom for f in frames], dtype=np.float64)
        self.gt = {n: f.T_world_cam for n, f in zip(self.names, frames, strict=True)}


@pytest.fixture(scope="module")
def tiny() -> _Tiny:
    scene = build_scene("tiny")
    renderer = Renderer(scene, CameraConfig(width=320, height=180))
    robot = RobotConfig()  # default odometry noise (2 % per step on v and w)
    grid = OccupancyGrid.from_scene(scene, robot.radius)
    # No initial spin: 26 frames of turning in place have no parallax and would dominate a 40-frame DB.
    ecfg = ExploreConfig(db_size=N_FRAMES, seed=0, initial_spin=False)
    frames = list(explore(scene, renderer, robot, grid, ecfg))
    return _Tiny(frames, renderer.K, scene_extent(scene))


@pytest.fixture(scope="module")
def tiny_result(tiny: _Tiny, tmp_path_factory: pytest.TempPathFactory) -> SfmResult:
    cfg = SfmConfig(num_threads=2, seed=0)
    stages: list[str] = []
    res = run_sfm(tiny.images, tiny.names, tiny.K, tiny.odom, cfg, tmp_path_factory.mktemp("sfm_tiny"),
                  on_progress=lambda stage, done, total: stages.append(stage))
    assert {"extract", "match", "map", "align"} <= set(stages)
    return res


def test_tiny_registers_and_matches_ground_truth(tiny: _Tiny, tiny_result: SfmResult) -> None:
    s = tiny_result.stats
    assert s.num_images == N_FRAMES and s.pairing == "exhaustive"
    assert s.registered_fraction >= 0.95
    assert s.num_points > 500 and s.mean_reprojection_error_px < 1.0
    ev = evaluate_poses(tiny_result.model.poses, tiny.gt)
    assert ev.num_images == s.num_registered
    assert ev.ate_rmse_m < 0.02 * tiny.extent
    assert ev.rot_err_max_deg < 1.0
    assert tiny_result.gate_failures == ()


def test_tiny_metric_scale_and_gravity_from_odometry(tiny: _Tiny, tiny_result: SfmResult) -> None:
    al = tiny_result.alignment
    assert al is not None
    ev = evaluate_poses(tiny_result.model.poses, tiny.gt)
    assert scale_error(al.sim.scale, ev.sim.scale) < 0.05
    assert gravity_error_deg(al.gravity_sfm, ev.sim) < 1.0
    assert al.inlier_fraction >= 0.9 and al.rmse_frac < 0.05
    # Metric poses (odometry frame = robot start frame) land on the ground truth given the start pose.
    T_world_odom = pose2d_to_matrix(*tiny.frames[0].pose_gt)
    metric = tiny_result.metric_poses()
    err = [np.linalg.norm((T_world_odom @ metric[n])[:3, 3] - tiny.gt[n][:3, 3]) for n in metric]
    assert float(np.sqrt(np.mean(np.square(err)))) < 0.05
    pts = tiny_result.metric_points()
    assert pts.shape == tiny_result.model.points_xyz.shape
    # Most sparse points lie inside the room's height band (floor z = 0 .. ceiling).
    z = (T_world_odom[:3, :3] @ pts.T).T[:, 2] + T_world_odom[2, 3]
    assert np.mean((z > -0.1) & (z < 3.5)) > 0.95


def test_tiny_sidecar_loads_with_pycolmap(tiny_result: SfmResult) -> None:
    rec = pycolmap.Reconstruction(str(tiny_result.model_dir))
    assert rec.num_reg_images() == tiny_result.stats.num_registered
    assert rec.num_points3D() == tiny_result.stats.num_points
    cam = rec.cameras[min(rec.cameras.keys())]
    assert cam.model_name == "PINHOLE"
    names = {rec.image(i).name for i in rec.reg_image_ids()}
    assert names == {n + ".png" for n in tiny_result.model.poses}
    assert tiny_result.model.points_rgb.dtype == np.uint8 and tiny_result.model.points_rgb.max() > 0
    assert np.all(tiny_result.model.track_lengths >= 2)


def test_tiny_odometry_gate_flags_inconsistent_odometry(tiny: _Tiny, tiny_result: SfmResult) -> None:
    cfg = SfmConfig()
    alignment, failures = check_gates(tiny_result.model, tiny.names, tiny.odom, cfg)
    assert alignment is not None and failures == []
    # Odometry of another run: shuffle the frames -> the reconstruction disagrees with it.
    rng = np.random.default_rng(0)
    shuffled = tiny.odom[rng.permutation(len(tiny.odom))]
    _, failures = check_gates(tiny_result.model, tiny.names, shuffled, cfg)
    assert any("odometry inconsistency" in f for f in failures)


def _gray_frames(tiny: _Tiny, k: int) -> tuple[list[np.ndarray], list[str], np.ndarray]:
    idx = list(range(k))
    images = [tiny.images[i] for i in idx] + [np.full_like(tiny.images[0], 128)]
    names = [tiny.names[i] for i in idx] + ["gray"]
    odom = np.concatenate([tiny.odom[idx], tiny.odom[idx[-1:]]])
    return images, names, odom


def test_tiny_gate_modes_and_determinism(tiny: _Tiny, tmp_path: Path) -> None:
    # 12 consecutive frames + one featureless frame that cannot register: a 100 % gate fails.
    images, names, odom = _gray_frames(tiny, 12)
    cfg = SfmConfig(num_threads=2, pairing="sequential+odometry", seq_overlap=4, min_registered_fraction=1.0,
                    gate_mode="warn", seed=3)
    results = []
    for k in range(2):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            results.append(run_sfm(images, names, tiny.K, odom, cfg, tmp_path / f"run{k}"))
        assert any(issubclass(w.category, SfmGateWarning) for w in caught)
    a, b = results
    assert "gray" not in a.model.poses and len(a.model.poses) >= 11
    assert a.stats.pairing == "sequential+odometry" and a.stats.num_candidate_pairs < 13 * 12 // 2
    assert any("min_registered_fraction" in f for f in a.gate_failures)
    # Same config + seed -> identical output.
    assert a.model.poses.keys() == b.model.poses.keys()
    assert all(np.array_equal(a.model.poses[n], b.model.poses[n]) for n in a.model.poses)
    assert np.array_equal(a.model.points_xyz, b.model.points_xyz)
    ev = evaluate_poses(a.model.poses, tiny.gt)
    assert ev.ate_rmse_m < 0.02 * tiny.extent
    # Fail mode raises; run it with the global mapper (GLOMAP): its model must fail only the registration
    # gate (the featureless frame), i.e. agree with odometry.
    strict = dataclasses.replace(cfg, gate_mode="fail", mapper="global")
    with pytest.raises(SfmGateError, match="min_registered_fraction") as info:
        run_sfm(images, names, tiny.K, odom, strict, tmp_path / "r3")
    assert len(info.value.failures) == 1 and "registered 12/13" in info.value.failures[0]


def test_featureless_images_give_no_model(tiny: _Tiny, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    flat = [np.full((180, 320, 3), int(v), dtype=np.uint8) for v in rng.integers(60, 200, size=6)]
    with pytest.raises(SfmNoModelError, match="no model"):
        run_sfm(flat, [f"g{i}" for i in range(6)], tiny.K, tiny.odom[:6], SfmConfig(num_threads=2), tmp_path)


def test_worker_timeout_is_a_clean_error(tiny: _Tiny, tmp_path: Path) -> None:
    cfg = SfmConfig(num_threads=1, worker_timeout_s=0.2)
    with pytest.raises(SfmWorkerError, match="timeout"):
        run_sfm(tiny.images[:10], tiny.names[:10], tiny.K, None, cfg, tmp_path)


def test_bad_inputs_name_the_field(tiny: _Tiny, tmp_path: Path) -> None:
    imgs, names = tiny.images[:3], tiny.names[:3]
    with pytest.raises(SfmInputError, match="K is None"):
        run_sfm(imgs, names, None, None, SfmConfig(), tmp_path)
    with pytest.raises(SfmInputError, match="names"):
        run_sfm(imgs, names[:2], tiny.K, None, SfmConfig(), tmp_path)
    with pytest.raises(SfmInputError, match="odom"):
        run_sfm(imgs, names, tiny.K, tiny.odom[:2], SfmConfig(), tmp_path)
    with pytest.raises(SfmInputError, match=r"images\[1\]"):
        run_sfm([imgs[0], imgs[1].astype(np.float32), imgs[2]], names, tiny.K, None, SfmConfig(), tmp_path)
    with pytest.raises(SfmInputError, match="does not exist"):
        missing = [tmp_path / "missing.png", tmp_path / "m2.png"]
        run_sfm(missing, ["a", "b"], tiny.K, None, SfmConfig(), tmp_path)
    assert math.isfinite(tiny.extent)
