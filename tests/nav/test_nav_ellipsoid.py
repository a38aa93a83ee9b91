"""Point/sphere-to-ellipsoid distance: closed forms, dense-sampling reference, sign convention, pruning."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.nav.ellipsoid import (
    EllipsoidConfig,
    EllipsoidSet,
    min_distance,
    quat_wxyz_to_rotmat,
    signed_distance_local,
    sphere_collides,
)
from pipeline.nav.errors import NavInputError


def _random_gaussians(rng: np.random.Generator, n: int, lo: float = 0.05, hi: float = 0.6):
    means = rng.uniform(-3.0, 3.0, (n, 3))
    quats = rng.normal(size=(n, 4))
    scales = np.exp(rng.uniform(np.log(lo), np.log(hi), (n, 3)))
    return means, quats, scales


def test_sphere_matches_closed_form() -> None:
    rng = np.random.default_rng(0)
    r = 0.7
    mu = np.array([[0.3, -0.2, 1.0]])
    ell = EllipsoidSet.from_gaussians(mu, rng.normal(size=(1, 4)), np.full((1, 3), r))
    pts = mu + rng.normal(size=(200, 3)) * 1.2
    expected = np.linalg.norm(pts - mu, axis=1) - r
    np.testing.assert_allclose(min_distance(pts, ell), expected, atol=1e-7)


def test_axis_aligned_ellipsoid_on_axes() -> None:
    a, b, c = 3.0, 2.0, 1.0
    ell = EllipsoidSet.from_gaussians(np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), np.array([[b, c, a]]))
    # semi-axes along x = b, y = c, z = a (sorting must not change the geometry)
    pts = np.array(
        [
            [b + 0.5, 0, 0],
            [-(b + 2.0), 0, 0],
            [0, c + 1.0, 0],
            [0, -(c + 0.25), 0],
            [0, 0, a + 0.3],
            [0, 0, -a - 4],
        ]
    )
    np.testing.assert_allclose(ell.min_distance(pts), [0.5, 2.0, 1.0, 0.25, 0.3, 4.0], atol=1e-9)
    # inside on the minor (y) axis: closest surface point is straight along it -> -(c - |y|)
    inside = np.array([[0, 0.4, 0], [0, -0.9, 0], [0, 0, 0]])
    np.testing.assert_allclose(ell.min_distance(inside), [-(c - 0.4), -(c - 0.9), -c], atol=1e-6)


def test_sign_convention_inside_negative_surface_zero() -> None:
    rng = np.random.default_rng(1)
    means, quats, scales = _random_gaussians(rng, 1)
    ell = EllipsoidSet.from_gaussians(means, quats, scales)
    R = quat_wxyz_to_rotmat(quats)[0]
    dirs = rng.normal(size=(50, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    for k, expected_sign in ((0.5, -1.0), (1.0, 0.0), (1.7, 1.0)):
        pts = means[0] + (k * dirs * scales[0]) @ R.T  # Mahalanobis radius k
        d = ell.min_distance(pts)
        if expected_sign == 0.0:
            np.testing.assert_allclose(d, 0.0, atol=1e-9)
        else:
            assert np.all(np.sign(d) == expected_sign)


def test_random_rotated_ellipsoids_match_dense_sampling() -> None:
    rng = np.random.default_rng(2)
    n_theta, n_phi = 360, 720
    th, ph = np.meshgrid(np.linspace(0, np.pi, n_theta), np.linspace(0, 2 * np.pi, n_phi, endpoint=False))
    unit = np.column_stack(
        [(np.sin(th) * np.cos(ph)).ravel(), (np.sin(th) * np.sin(ph)).ravel(), np.cos(th).ravel()]
    )
    for trial in range(3):
        means, quats, scales = _random_gaussians(rng, 1, 0.2, 1.5)
        R = quat_wxyz_to_rotmat(quats)[0]
        surface = means[0] + (unit * scales[0]) @ R.T
        ell = EllipsoidSet.from_gaussians(means, quats, scales)
        pts = means[0] + rng.normal(size=(12, 3)) * scales[0].max() * (0.6 if trial == 2 else 1.5)
        d = ell.min_distance(pts)
        ref = np.array([np.min(np.linalg.norm(surface - p, axis=1)) for p in pts])
        tol = 2.0 * np.pi * scales[0].max() / n_theta
        assert np.all(ref >= np.abs(d) - 1e-9), "sampled surface cannot be closer than the exact distance"
        assert np.all(ref - np.abs(d) <= tol)
        inside = np.sum(((pts - means[0]) @ R / scales[0]) ** 2, axis=1) < 1.0
        assert np.array_equal(d < 0, inside)
        if trial == 2:
            assert inside.any()


def test_closest_point_lies_on_the_surface() -> None:
    rng = np.random.default_rng(3)
    axes = np.sort(rng.uniform(0.1, 2.0, (300, 3)), axis=1)[:, ::-1]
    p = rng.normal(size=(300, 3)) * 2.0
    d, x = signed_distance_local(p, axes)
    np.testing.assert_allclose(np.sum((x / axes) ** 2, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.abs(d), np.linalg.norm(x - p, axis=1), atol=1e-12)


def test_pruning_equals_brute_force() -> None:
    rng = np.random.default_rng(4)
    means, quats, scales = _random_gaussians(rng, 600, 0.01, 0.3)
    scales[:5] *= 10.0  # a few huge Gaussians spread over the buckets
    ell = EllipsoidSet.from_gaussians(means, quats, scales)
    pts = rng.uniform(-4.0, 4.0, (400, 3))
    pts[:20] = means[:20]  # some points deep inside
    pruned = ell.min_distance(pts, prune=True)
    brute = ell.min_distance(pts, prune=False)
    np.testing.assert_allclose(pruned, brute, rtol=0, atol=1e-12)
    assert np.all(pruned[:20] < 0)
    for r in (0.0, 0.05, 0.3):
        np.testing.assert_array_equal(sphere_collides(pts, r, ell), brute <= r)


def test_opacity_filter_and_similarity_transform() -> None:
    rng = np.random.default_rng(5)
    means, quats, scales = _random_gaussians(rng, 50)
    opac = np.linspace(0.0, 1.0, 50)
    ell = EllipsoidSet.from_gaussians(means, quats, scales, opac, EllipsoidConfig(opacity_min=0.5))
    assert len(ell) == int(np.sum(opac >= 0.5))
    pts = rng.uniform(-3, 3, (30, 3))
    keep = opac >= 0.5
    ref = EllipsoidSet.from_gaussians(means[keep], quats[keep], scales[keep])
    np.testing.assert_allclose(ell.min_distance(pts), ref.min_distance(pts), atol=1e-12)
    # confidence scale 2 == scales doubled
    big = EllipsoidSet.from_gaussians(means, quats, scales, cfg=EllipsoidConfig(confidence_scale=2.0))
    np.testing.assert_allclose(
        big.min_distance(pts),
        EllipsoidSet.from_gaussians(means, quats, 2 * scales).min_distance(pts),
        atol=1e-12,
    )
    # world = s R x + t scales distances by s
    s, Rw, t = 2.5, quat_wxyz_to_rotmat(rng.normal(size=(1, 4)))[0], np.array([1.0, -2.0, 0.5])
    world = EllipsoidSet.from_gaussians(means, quats, scales, world_from_splat=(s, Rw, t))
    d_splat = EllipsoidSet.from_gaussians(means, quats, scales).min_distance(pts)
    np.testing.assert_allclose(world.min_distance(s * pts @ Rw.T + t), s * d_splat, atol=1e-9)


def test_band_filter_uses_exact_vertical_extent() -> None:
    means = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    quats = np.array(
        [[1.0, 0, 0, 0], [np.cos(np.pi / 8), np.sin(np.pi / 8), 0, 0]]
    )  # 2nd tilted 45 deg about x
    scales = np.array([[1.0, 1.0, 0.01], [0.1, 0.5, 0.1]])
    ell = EllipsoidSet.from_gaussians(means, quats, scales)
    lo, hi = ell.z_extent()
    np.testing.assert_allclose(hi[0], 0.01, atol=1e-12)
    np.testing.assert_allclose(hi[1] - 1.0, np.hypot(0.5, 0.1) / np.sqrt(2), atol=1e-12)
    assert len(ell.in_band(0.05, 2.0)) == 1


def test_bad_input_names_the_field() -> None:
    with pytest.raises(NavInputError, match="scales"):
        EllipsoidSet.from_gaussians(np.zeros((2, 3)), np.ones((2, 4)), -np.ones((2, 3)))
    with pytest.raises(NavInputError, match="quats_wxyz"):
        EllipsoidSet.from_gaussians(np.zeros((2, 3)), np.ones((3, 4)), np.ones((2, 3)))
    with pytest.raises(NavInputError, match="opacities"):
        EllipsoidSet.from_gaussians(
            np.zeros((2, 3)), np.ones((2, 4)), np.ones((2, 3)), cfg=EllipsoidConfig(0.5, 0.1)
        )
    ell = EllipsoidSet.from_gaussians(np.zeros((1, 3)), np.ones((1, 4)), np.ones((1, 3)))
    with pytest.raises(NavInputError, match="points"):
        ell.min_distance(np.zeros((4, 2)))
    with pytest.raises(NavInputError, match="radius"):
        ell.sphere_collides(np.zeros((1, 3)), -1.0)
