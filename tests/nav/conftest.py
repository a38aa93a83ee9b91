"""Shared fixtures of the nav tests: a tiny synthetic splat scene and its numpy splatter."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import torch
from numpy.typing import NDArray

from pipeline.geometry import intrinsics_from_fov
from pipeline.nav.camera import CameraRig
from pipeline.nav.perceptual import EfficientNetPerceptual, PerceptualConfig

F64 = NDArray[np.float64]


def make_room(seed: int = 0, n_per_wall: int = 80, half: float = 3.0) -> tuple[F64, F64]:
    """Coloured isotropic blobs on the four walls of a square room plus two pillars.

    Returns:
        means (N, 3) and colours (N, 3) in [0, 1].
    """
    rng = np.random.default_rng(seed)
    pts, cols = [], []
    for w in range(4):
        t = rng.uniform(-half, half, n_per_wall)
        z = rng.uniform(0.1, 1.6, n_per_wall)
        c = np.full_like(t, half if w % 2 == 0 else -half)
        pts.append(np.column_stack([t, c, z]) if w < 2 else np.column_stack([c, t, z]))
        cols.append(rng.uniform(0.0, 1.0, (n_per_wall, 3)))
    for cx, cy in ((1.0, 1.2), (-1.3, -0.8)):
        z = np.linspace(0.1, 1.5, 8)
        pts.append(np.column_stack([np.full(8, cx), np.full(8, cy), z]))
        cols.append(np.tile(rng.uniform(0.0, 1.0, 3), (8, 1)))
    return np.concatenate(pts), np.concatenate(cols)


def splat_render(
    means: F64, colors: F64, sigma: float, viewmats: F64, K: F64, width: int, height: int
) -> F64:
    """Front-to-back alpha compositing of isotropic 3D Gaussians (pinhole projection, grey background).

    Returns:
        (B, H, W, 3) float images in [0, 1].
    """
    out = np.empty((viewmats.shape[0], height, width, 3))
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    for b in range(viewmats.shape[0]):
        pc = means @ viewmats[b, :3, :3].T + viewmats[b, :3, 3]
        ok = pc[:, 2] > 0.05
        order = np.argsort(pc[ok, 2])
        pc, col = pc[ok][order], colors[ok][order]
        px = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
        py = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
        s2 = (K[0, 0] * sigma / pc[:, 2]) ** 2
        img = np.zeros((height, width, 3))
        trans = np.ones((height, width))
        for i in range(pc.shape[0]):
            a = 0.9 * np.exp(-0.5 * ((u - px[i]) ** 2 + (v - py[i]) ** 2) / s2[i])
            img += (trans * a)[..., None] * col[i]
            trans *= 1.0 - a
        out[b] = img + trans[..., None] * 0.5
    return out


@pytest.fixture(scope="session")
def room() -> tuple[F64, F64]:
    return make_room()


@pytest.fixture(scope="session")
def rig() -> CameraRig:
    return CameraRig.level(0.6)


@pytest.fixture(scope="session")
def render_poses(room: tuple[F64, F64], rig: CameraRig) -> Callable[[F64], F64]:
    means, cols = room
    width, height = 64, 48
    K = intrinsics_from_fov(width, height, 90.0)
    return rig.pose_render_fn(lambda V: splat_render(means, cols, 0.15, V, K, width, height))


@pytest.fixture(scope="session")
def lite0() -> EfficientNetPerceptual:
    torch.set_num_threads(1)
    return EfficientNetPerceptual(PerceptualConfig(size=(64, 96)))
