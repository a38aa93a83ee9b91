"""Pose search (TPE + retrieval seeds + refinement) on a synthetic splat rendered by the test's numpy
splatter."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from pipeline.geometry import camera_pose
from pipeline.nav.camera import CameraRig
from pipeline.nav.ellipsoid import EllipsoidSet
from pipeline.nav.errors import NavInputError
from pipeline.nav.perceptual import EfficientNetPerceptual
from pipeline.nav.posesearch import (
    PoseEstimate,
    PoseSearchConfig,
    make_collision_fn,
    pe_sr,
    pe_success,
    pose_error,
    retrieve,
    search_pose,
    sweep_lattice,
)

Render = Callable[[np.ndarray], np.ndarray]


@pytest.fixture(scope="module")
def db(render_poses: Render, lite0: EfficientNetPerceptual) -> tuple[np.ndarray, np.ndarray]:
    g = np.linspace(-1.8, 1.8, 4)
    yaws = np.arange(6) * np.pi / 3 - np.pi
    poses = np.array([(x, y, a) for x in g for y in g for a in yaws])
    return poses, lite0.descriptor(render_poses(poses))


def test_recovers_held_out_views(render_poses: Render, lite0: EfficientNetPerceptual, db) -> None:
    db_poses, db_desc = db
    # held-out views between DB views: DB pose + (0.2 m, -0.15 m, 11.5 deg), DB poses picked by a fixed RNG
    picks = np.random.default_rng(11).choice(len(db_poses), 3, replace=False)
    targets = db_poses[picks] + np.array([0.2, -0.15, 0.2])
    cfg = PoseSearchConfig(n_trials=120, seed=0)
    ests = [
        search_pose(render_poses(t[None])[0], render_poses, None, db_poses, db_desc, cfg, lite0)
        for t in targets
    ]
    errs = np.array([pose_error(e, t) for e, t in zip(ests, targets, strict=True)])
    ok = (errs[:, 0] <= 0.3) & (errs[:, 1] <= 15.0)
    print("pose errors (m, deg):", errs.round(3).tolist())
    assert ok.sum() >= 2, f"errors (m, deg): {errs.round(3).tolist()}"
    assert pe_sr(ests, list(targets), 0.3, 15.0) == ok.mean()
    for e in ests:
        assert e.trials == 120 and e.history_losses.shape == (120,) and 0.0 <= e.confidence <= 1.0
        assert e.loss == e.history_losses.min()


def test_seeds_are_the_first_trials_and_search_is_deterministic(
    render_poses: Render, lite0: EfficientNetPerceptual, db
) -> None:
    db_poses, db_desc = db
    target = render_poses(db_poses[7][None])[0]
    assert retrieve(lite0.descriptor(target)[0], db_desc, 1)[0] == 7
    cfg = PoseSearchConfig(n_trials=24, batch_size=8, seed=3, n_seeds=4, n_startup_trials=4)
    a = search_pose(target, render_poses, None, db_poses, db_desc, cfg, lite0)
    b = search_pose(target, render_poses, None, db_poses, db_desc, cfg, lite0)
    assert a.seed_indices[0] == 7 and len(a.seed_indices) == 4
    np.testing.assert_allclose(a.history_poses[:4], db_poses[list(a.seed_indices)], atol=1e-12)
    np.testing.assert_array_equal(a.history_poses, b.history_poses)
    np.testing.assert_array_equal(a.history_losses, b.history_losses)
    assert a.loss == pytest.approx(0.0, abs=1e-6)  # the exact DB view is among the seeds
    c = search_pose(
        target, render_poses, None, db_poses, db_desc, PoseSearchConfig(n_trials=24, seed=4), lite0
    )
    assert not np.array_equal(a.history_poses, c.history_poses)


def test_collision_term_adds_the_penalty(render_poses: Render, lite0: EfficientNetPerceptual, db) -> None:
    db_poses, _ = db
    # a pillar of Gaussians at the origin; the robot sphere (r = 0.3) at camera height collides near it
    zs = np.linspace(0.1, 1.5, 8)
    pillar = EllipsoidSet.from_gaussians(
        np.column_stack([np.zeros(8), np.zeros(8), zs]), np.tile([1.0, 0, 0, 0], (8, 1)), np.full((8, 3), 0.1)
    )
    collides = make_collision_fn(pillar, z=0.6, radius=0.3)
    np.testing.assert_array_equal(collides(np.array([[0.2, 0.1, 0.0], [0.5, 0.0, 1.0]])), [True, False])
    target = render_poses(np.array([[0.5, 0.5, 0.3]]))[0]
    cfg = PoseSearchConfig(
        n_trials=16,
        seed=0,
        n_seeds=0,
        refine_fraction=0.0,
        n_startup_trials=16,
        collision_penalty=1.0,
        bounds_margin=0.0,
    )
    near = np.array([[0.0, 0.0, 0.0], [0.1, -0.1, 1.0]])
    est = search_pose(target, render_poses, collides, near, None, cfg, lite0)
    hit = collides(est.history_poses)
    assert hit.any()
    plain = lite0.distance(target, render_poses(est.history_poses))
    np.testing.assert_allclose(est.history_losses, plain + hit, atol=1e-9)


def test_confidence_follows_the_runner_up_gap(
    render_poses: Render, lite0: EfficientNetPerceptual, db
) -> None:
    db_poses, db_desc = db
    target = render_poses(np.array([[0.4, -0.3, 2.0]]))[0]
    cfg = PoseSearchConfig(
        n_trials=32, seed=1, basin_radius=0.5, basin_yaw_deg=30.0, confidence_temperature=0.05
    )
    est = search_pose(target, render_poses, None, db_poses, db_desc, cfg, lite0)
    hp, hl = est.history_poses, est.history_losses
    far = (np.hypot(hp[:, 0] - est.x, hp[:, 1] - est.y) > 0.5) | (
        np.abs((hp[:, 2] - est.yaw + np.pi) % (2 * np.pi) - np.pi) > np.radians(30.0)
    )
    assert far.any()
    assert est.runner_up_gap == pytest.approx(hl[far].min() - est.loss, abs=1e-12)
    assert est.confidence == pytest.approx(1.0 - np.exp(-est.runner_up_gap / 0.05), abs=1e-12)
    # a sharper temperature can only raise the confidence for the same search
    sharper = search_pose(
        target,
        render_poses,
        None,
        db_poses,
        db_desc,
        PoseSearchConfig(n_trials=32, seed=1, confidence_temperature=0.01),
        lite0,
    )
    assert sharper.confidence >= est.confidence


def test_pose_error_and_pe_sr() -> None:
    assert pose_error((1.0, 2.0, np.radians(179.0)), (1.3, 2.4, np.radians(-179.0))) == pytest.approx(
        (0.5, 2.0)
    )
    est = PoseEstimate(x=0.0, y=0.0, yaw=0.0, loss=0.1, confidence=1.0, trials=1, runner_up_gap=np.inf)
    assert pe_success(est, (0.4, 0.0, np.radians(29.0)), radius=0.5)
    assert not pe_success(est, (0.4, 0.0, np.radians(31.0)), radius=0.5)
    assert not pe_success(est, (0.6, 0.0, 0.0), radius=0.5)
    assert pe_sr([est, est], [(0.0, 0.1, 0.0), (3.0, 0.0, 0.0)], radius=0.5) == 0.5
    with pytest.raises(NavInputError, match="pe_sr"):
        pe_sr([], [], radius=0.5)


def test_camera_rig_from_training_cameras() -> None:
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(-2, 2, 20), rng.uniform(-2, 2, 20), rng.uniform(-np.pi, np.pi, 20)])
    cams = np.stack([camera_pose(x, y, a, 0.5 + 0.01 * rng.normal(), pitch=0.12) for x, y, a in poses])
    rig = CameraRig.from_training_cameras(cams)
    assert rig.height == pytest.approx(0.5, abs=0.01)
    # rig.pitch is positive when the optical axis points below the horizon
    assert rig.pitch == pytest.approx(np.arcsin(-cams[0, 2, 2]), abs=1e-9) and abs(
        rig.pitch
    ) == pytest.approx(0.12)
    assert rig.roll == pytest.approx(0.0, abs=1e-9)
    down = CameraRig.level(0.5, pitch=0.2)
    assert down.pitch == pytest.approx(0.2) and down.T_world_cam(np.zeros((1, 3)))[0, 2, 2] < 0
    T = rig.T_world_cam(poses)
    np.testing.assert_allclose(T[:, :3, :3], cams[:, :3, :3], atol=1e-9)
    np.testing.assert_allclose(T[:, :2, 3], poses[:, :2], atol=1e-12)
    np.testing.assert_allclose(rig.viewmats(poses) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    with pytest.raises(NavInputError, match="T_world_cams"):
        CameraRig.from_training_cameras(np.eye(3))


def test_bad_db_raises(render_poses: Render, lite0: EfficientNetPerceptual) -> None:
    target = render_poses(np.zeros((1, 3)))[0]
    with pytest.raises(NavInputError, match="db_poses"):
        search_pose(target, render_poses, None, np.zeros((3, 2)), None, PoseSearchConfig(n_trials=2), lite0)
    with pytest.raises(NavInputError, match="db_descriptors"):
        search_pose(
            target,
            render_poses,
            None,
            np.zeros((3, 3)),
            np.zeros((2, 1888)),
            PoseSearchConfig(n_trials=2),
            lite0,
        )
    with pytest.raises(NavInputError, match="n_trials"):
        PoseSearchConfig(n_trials=0)


def test_sweep_lattice_covers_the_bounds_without_colliding_cells() -> None:
    lo, hi = np.array([-1.0, 0.0]), np.array([1.0, 1.0])
    full = sweep_lattice(lo, hi, 0.5, 4, None)
    cells = np.unique(full[:, :2], axis=0)
    assert len(cells) == 4 * 2 and full.shape == (8 * 4, 3)
    assert np.all(cells >= lo) and np.all(cells <= hi)
    xs, ys = np.unique(cells[:, 0]), np.unique(cells[:, 1])
    np.testing.assert_allclose(np.diff(xs), 0.5) and np.testing.assert_allclose(np.diff(ys), 0.5)
    # the lattice is centred in the bounds
    assert xs[0] - lo[0] == pytest.approx(hi[0] - xs[-1]) and ys[0] - lo[1] == pytest.approx(hi[1] - ys[-1])
    np.testing.assert_allclose(np.sort(np.unique(full[:, 2])), [-np.pi, -np.pi / 2, 0.0, np.pi / 2])
    # cells reported as colliding (x > 0) are dropped for every heading
    free = sweep_lattice(lo, hi, 0.5, 4, lambda q: q[:, 0] > 0)
    assert len(free) == 4 * 4 and np.all(free[:, 0] < 0)
    with pytest.raises(NavInputError, match="spacing"):
        sweep_lattice(lo, hi, 0.0, 4, None)
    with pytest.raises(NavInputError, match="grid_keep"):
        PoseSearchConfig(grid_spacing=0.5, grid_keep=0)


def test_coarse_sweep_finds_a_view_that_no_db_image_faces(render_poses: Render, lite0: EfficientNetPerceptual) -> None:
    """All DB images face +x from the room's west half; the query stands in the east half facing -y. Retrieval
    has nothing to offer, the lattice sweep (coarse loss at a lower working resolution) finds the basin."""
    from pipeline.nav.perceptual import PerceptualConfig

    db_poses = np.array([(x, y, 0.0) for x in (-2.0, -1.5) for y in (-2.0, -1.0, 0.0, 1.0, 2.0)])
    db_desc = lite0.descriptor(render_poses(db_poses))
    truth = np.array([1.9, 0.35, -np.pi / 2 + 0.15])
    target = render_poses(truth[None])[0]
    cfg = PoseSearchConfig(n_trials=32, seed=0, bounds_margin=0.0, grid_spacing=0.6, grid_yaws=8, grid_keep=4,
                           grid_refine_evals=8)
    # the DB bounds would exclude the query: give the search the room's bounds through two extra DB rows
    bounded = np.vstack([db_poses, [[-2.4, -2.4, 0.0], [2.4, 2.4, 0.0]]])
    desc = np.vstack([db_desc, db_desc[:2]])
    coarse = EfficientNetPerceptual(PerceptualConfig(size=(32, 64)))
    est = search_pose(target, render_poses, None, bounded, desc, cfg, lite0, coarse_metric=coarse)
    lattice = sweep_lattice(np.array([-2.4, -2.4]), np.array([2.4, 2.4]), 0.6, 8, None)
    assert est.coarse_trials == len(lattice) + 4 * 8
    assert est.trials == 32 and est.sweep_poses.shape == (4, 3)
    pos, yaw = pose_error(est, truth)
    assert pos <= 0.3 and yaw <= 15.0, f"{pos:.2f} m, {yaw:.1f} deg"
    # the sweep winners are fine trials right after the retrieval seeds
    n_seeds = len(est.seed_indices)
    np.testing.assert_allclose(est.history_poses[n_seeds : n_seeds + 4, :2], est.sweep_poses[:, :2])


def test_coarse_bank_gives_the_same_search_without_rendering_the_lattice_per_query(
    render_poses: Render, lite0: EfficientNetPerceptual
) -> None:
    """The lattice is query-independent: encoded once, it must give bit-identical searches, and the bank's
    renders are the only lattice renders (a query then renders just its refinement and fine trials)."""
    from pipeline.nav.perceptual import PerceptualConfig
    from pipeline.nav.posesearch import build_coarse_bank

    db_poses = np.array([(x, y, a) for x in (-1.5, 1.5) for y in (-1.5, 1.5) for a in (0.0, np.pi / 2)])
    db_desc = lite0.descriptor(render_poses(db_poses))
    cfg = PoseSearchConfig(n_trials=16, seed=0, grid_spacing=0.8, grid_yaws=6, grid_keep=3, grid_refine_evals=4)
    coarse = EfficientNetPerceptual(PerceptualConfig(size=(32, 64)))
    calls: list[int] = []

    def counted(q: np.ndarray) -> np.ndarray:
        calls.append(len(q))
        return render_poses(q)

    bank = build_coarse_bank(counted, coarse, None, db_poses, cfg)
    assert sum(calls) == len(bank.poses) > 0 and bank.nbytes > 0
    for truth in (np.array([0.9, -0.4, 2.0]), np.array([-1.0, 1.1, -0.7])):
        target = render_poses(truth[None])[0]
        calls.clear()
        plain = search_pose(target, render_poses, None, db_poses, db_desc, cfg, lite0, coarse_render_fn=counted,
                            coarse_metric=coarse)
        assert sum(calls) == len(bank.poses) + 3 * 4
        calls.clear()
        banked = search_pose(target, render_poses, None, db_poses, db_desc, cfg, lite0, coarse_render_fn=counted,
                             coarse_metric=coarse, coarse_bank=bank)
        assert sum(calls) == 3 * 4  # only the basins' refinement renders
        np.testing.assert_array_equal(banked.sweep_poses, plain.sweep_poses)
        np.testing.assert_array_equal(banked.history_poses, plain.history_poses)
        np.testing.assert_array_equal(banked.history_losses, plain.history_losses)
        assert banked.coarse_trials == plain.coarse_trials
    other = PoseSearchConfig(n_trials=16, grid_spacing=0.5, grid_yaws=6)
    with pytest.raises(NavInputError, match="coarse_bank: built with spacing 0.8"):
        search_pose(target, render_poses, None, db_poses, db_desc, other, lite0, coarse_metric=coarse,
                    coarse_bank=bank)
    with pytest.raises(NavInputError, match="grid_spacing must be > 0"):
        build_coarse_bank(counted, coarse, None, db_poses, PoseSearchConfig())
