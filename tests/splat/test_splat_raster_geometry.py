"""Projection, culling, binning, determinism and API behaviour of :func:`pipeline.splat.rasterization`."""

from __future__ import annotations

import dataclasses
import math
import sys

import numpy as np
import pytest
import torch

from pipeline.geometry import camera_pose, intrinsics_from_fov, matrix_from_quat_xyzw
from pipeline.splat import rasterization
from pipeline.splat._cpu import bin_gaussians_cpu
from pipeline.splat._project import project_gaussians
from pipeline.splat._torch_ref import bin_gaussians_torch
from pipeline.splat.rasterize import RasterizationInputError

W, H = 40, 30


def cam(
    x: float = 0.3, y: float = -0.2, yaw: float = 0.4, h: float = 0.5
) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
    """A robot camera: ``T_world_cam`` (4, 4), viewmats (1, 4, 4), Ks (1, 3, 3)."""
    T = camera_pose(x, y, yaw, h, pitch=0.1)
    viewmats = torch.from_numpy(np.linalg.inv(T)).float()[None]
    Ks = torch.from_numpy(intrinsics_from_fov(W, H, 90.0)).float()[None]
    return T, viewmats, Ks


def gaussians_at(
    points_cam: list[tuple[float, float, float]], T: np.ndarray, scale: float = 0.02
) -> list[torch.Tensor]:
    """Isotropic opaque Gaussians at camera-frame positions (converted to world)."""
    p = np.array([[*q, 1.0] for q in points_cam]) @ T.T
    n = len(points_cam)
    return [
        torch.from_numpy(p[:, :3]).float(),
        torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        torch.full((n, 3), scale),
        torch.full((n,), 0.9),
        torch.tensor([[1.0, 0.5, 0.25]]).repeat(n, 1),
    ]


def random_params(n: int, seed: int, T: np.ndarray) -> list[torch.Tensor]:
    g = np.random.default_rng(seed)
    z = g.uniform(1.0, 4.0, n)
    pc = np.stack([g.uniform(-1, 1, n) * z, g.uniform(-0.7, 0.7, n) * z, z], axis=1)
    pw = np.c_[pc, np.ones(n)] @ T.T
    return [
        torch.from_numpy(pw[:, :3]).float(),
        torch.from_numpy(g.normal(size=(n, 4))).float(),
        torch.from_numpy(np.exp(g.uniform(math.log(0.02), math.log(0.15), (n, 3)))).float(),
        torch.from_numpy(g.uniform(0.05, 0.95, n)).float(),
        torch.from_numpy(g.uniform(0, 1, (n, 3))).float(),
    ]


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_gaussian_in_front_lands_at_projected_pixel(backend: str) -> None:
    T, viewmats, Ks = cam()
    K = Ks[0].double().numpy()
    pc = (0.31, -0.17, 2.0)
    u = K[0, 0] * pc[0] / pc[2] + K[0, 2]
    v = K[1, 1] * pc[1] / pc[2] + K[1, 2]
    renders, alphas, meta = rasterization(*gaussians_at([pc], T), viewmats, Ks, W, H, backend=backend)
    assert meta["means2d"][0, 0].tolist() == pytest.approx([u, v], abs=1e-4)
    assert float(meta["depths"][0, 0]) == pytest.approx(2.0, abs=1e-5)
    row, col = divmod(int(torch.argmax(alphas[0, ..., 0])), W)
    assert (row, col) == (math.floor(v), math.floor(u))  # pixel (i, j) is sampled at (j + 0.5, i + 0.5)
    assert float(alphas.max()) > 0.5
    assert renders[0, row, col].tolist() == pytest.approx(
        (alphas[0, row, col, 0] * torch.tensor([1.0, 0.5, 0.25])).tolist()
    )


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_points_behind_camera_and_before_near_plane_are_culled(backend: str) -> None:
    T, viewmats, Ks = cam()
    # Behind the camera (mirror of a visible point), in front but before near_plane, and one visible.
    params = gaussians_at([(0.1, 0.1, -2.0), (0.0, 0.0, 0.05), (0.0, 0.1, 2.0)], T, scale=0.05)
    renders, alphas, meta = rasterization(*params, viewmats, Ks, W, H, near_plane=0.1, backend=backend)
    radii = meta["radii"][0]
    assert radii[0].tolist() == [0, 0] and radii[1].tolist() == [0, 0]
    assert bool((radii[2] > 0).all())
    assert meta["tiles_per_gauss"][0].tolist()[:2] == [0, 0]
    only_visible, alphas_v, _ = rasterization(*[p[2:] for p in params], viewmats, Ks, W, H, backend=backend)
    assert torch.equal(alphas, alphas_v) and torch.equal(renders, only_visible)
    behind_only, alphas_b, meta_b = rasterization(
        *[p[:1] for p in params], viewmats, Ks, W, H, backend=backend
    )
    assert (
        meta_b["n_isects"] == 0
        and float(alphas_b.abs().max()) == 0.0
        and float(behind_only.abs().max()) == 0.0
    )


def test_off_screen_and_faint_gaussians_are_culled() -> None:
    T, viewmats, Ks = cam()
    params = gaussians_at([(5.0, 0.0, 1.0), (0.0, 0.0, 2.0)], T)  # far outside the 90 deg view, centred
    params[3] = torch.tensor([0.9, 1.0 / 300.0])  # the centred one is below the 1/255 alpha threshold
    _, alphas, meta = rasterization(*params, viewmats, Ks, W, H, backend="cpu")
    assert meta["radii"].abs().sum() == 0 and meta["n_isects"] == 0 and float(alphas.max()) == 0.0


def test_projection_matches_independent_ewa() -> None:
    T, viewmats, Ks = cam()
    params = random_params(50, 1, T)
    proj = project_gaussians(*params[:4], viewmats, Ks, W, H, 0.01, 1e10, 0.3, 16)
    V = viewmats[0].double().numpy()
    K = Ks[0].double().numpy()
    for i in range(50):
        p = V[:3, :3] @ params[0][i].double().numpy() + V[:3, 3]
        w, x, y, z = params[1][i].double().numpy()
        R = matrix_from_quat_xyzw(np.array([x, y, z, w]))
        S = np.diag(params[2][i].double().numpy() ** 2)
        lim = np.array([(W - K[0, 2]) / K[0, 0], (H - K[1, 2]) / K[1, 1]]) + 0.3 * np.array(
            [W / 2 / K[0, 0], H / 2 / K[1, 1]]
        )
        neg = np.array([K[0, 2] / K[0, 0], K[1, 2] / K[1, 1]]) + 0.3 * np.array(
            [W / 2 / K[0, 0], H / 2 / K[1, 1]]
        )
        t = np.clip(p[:2] / p[2], -neg, lim) * p[2]
        J = np.array(
            [
                [K[0, 0] / p[2], 0, -K[0, 0] * t[0] / p[2] ** 2],
                [0, K[1, 1] / p[2], -K[1, 1] * t[1] / p[2] ** 2],
            ]
        )
        cov = J @ V[:3, :3] @ R @ S @ R.T @ V[:3, :3].T @ J.T + 0.3 * np.eye(2)
        inv = np.linalg.inv(cov)
        assert proj.conics[0, i].double().numpy() == pytest.approx(
            [inv[0, 0], inv[0, 1], inv[1, 1]], rel=1e-3, abs=1e-6
        )
        assert proj.means2d[0, i].double().numpy() == pytest.approx(
            K[:2, :2] @ (p[:2] / p[2]) + K[:2, 2], abs=1e-3
        )


def dense_reference(
    meta: dict, colors: torch.Tensor, width: int, height: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Untiled compositing over all visible Gaussians per pixel (sequential, gsplat rules), one camera.

    Returns:
        (H, W, 3) colours, (H, W) alpha, (H, W) bool "terminated early".
    """
    vis = torch.nonzero(meta["radii"][0].sum(-1) > 0)[:, 0]
    order = vis[torch.argsort(meta["depths"][0, vis].detach(), stable=True)]
    jj, ii = torch.meshgrid(torch.arange(width) + 0.5, torch.arange(height) + 0.5, indexing="xy")
    Tr = torch.ones(height, width, dtype=torch.float64)
    img = torch.zeros(height, width, 3, dtype=torch.float64)
    done = torch.zeros(height, width, dtype=torch.bool)
    for g in order.tolist():
        x, y = meta["means2d"][0, g].detach().double()
        a, b, c = meta["conics"][0, g].detach().double()
        dx, dy = x - jj, y - ii
        sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
        alpha = torch.clamp(float(meta["opacities"][0, g]) * torch.exp(-sigma), max=0.99)
        ok = (sigma >= 0) & (alpha >= 1 / 255) & ~done
        nt = Tr * (1 - alpha)
        stop = ok & (nt <= 1e-4)
        done |= stop
        ok &= ~stop
        img += torch.where(ok, alpha * Tr, 0.0)[..., None] * colors[g].double()
        Tr = torch.where(ok, nt, Tr)
    return img, 1 - Tr, done


def test_tiled_backends_match_untiled_dense_compositing() -> None:
    T, viewmats, Ks = cam()
    params = random_params(300, 2, T)
    params[2] = params[2] * 2.0
    params[3] = torch.full((300,), 0.97)  # opaque: many pixels terminate early
    out = {}
    for backend in ("torch", "cpu"):
        out[backend] = rasterization(*params, viewmats, Ks, W, H, backend=backend, tile_size=8)
    img, alpha, done = dense_reference(out["cpu"][2], params[4], W, H)
    assert int(done.sum()) > 20
    for backend, (renders, alphas, _) in out.items():
        assert torch.allclose(renders[0].double(), img, atol=1e-5), backend
        assert torch.allclose(alphas[0, ..., 0].double(), alpha, atol=1e-5), backend


def test_torch_and_numba_binning_agree() -> None:
    T, viewmats, Ks = cam()
    params = random_params(300, 3, T)
    Ks2 = Ks.repeat(2, 1, 1)
    vm2 = torch.cat(
        [viewmats, torch.from_numpy(np.linalg.inv(camera_pose(0.0, 0.0, 0.2, 0.5))).float()[None]]
    )
    proj = project_gaussians(*params[:4], vm2, Ks2, W, H, 0.01, 1e10, 0.3, 16)
    off_t, ids_t = bin_gaussians_torch(proj, 3, 2)
    off_c, ids_c = bin_gaussians_cpu(proj, 3, 2)
    assert ids_t.numel() > 300
    assert torch.equal(off_t, off_c) and torch.equal(ids_t, ids_c)
    # Each tile's list is depth-sorted.
    d = proj.depths.detach().reshape(-1)
    for t in range(off_c.numel() - 1):
        seg = d[ids_c[off_c[t] : off_c[t + 1]]]
        assert bool((seg[1:] >= seg[:-1]).all())
    # Depth ties (the cameras bin in parallel, each sorting its own Gaussians) keep index order, as in torch.
    tied = dataclasses.replace(proj, depths=torch.round(proj.depths.detach() * 2) / 2)
    assert int(torch.unique(tied.depths[tied.visible]).numel()) < int(tied.visible.sum()) // 4
    off_t, ids_t = bin_gaussians_torch(tied, 3, 2)
    off_c, ids_c = bin_gaussians_cpu(tied, 3, 2)
    assert torch.equal(off_t, off_c) and torch.equal(ids_t, ids_c)


def test_deterministic_outputs_and_gradients() -> None:
    T, viewmats, Ks = cam()
    results = []
    for _ in range(2):
        params = [p.requires_grad_(True) for p in random_params(200, 4, T)]
        renders, alphas, _ = rasterization(*params, viewmats, Ks, W, H, render_mode="RGB+ED", backend="cpu")
        (renders.square().sum() + alphas.sum()).backward()
        results.append([renders.detach(), alphas.detach()] + [p.grad for p in params])
    for a, b in zip(*results, strict=True):
        assert torch.equal(a, b)


def test_no_grad_fast_path_equals_autograd_path_and_batches_cameras() -> None:
    T, viewmats, Ks = cam()
    params = random_params(200, 5, T)
    vm2 = torch.cat(
        [viewmats, torch.from_numpy(np.linalg.inv(camera_pose(0.0, 0.1, -0.2, 0.5))).float()[None]]
    )
    with torch.no_grad():
        r_ng, a_ng, _ = rasterization(*params, vm2, Ks.repeat(2, 1, 1), W, H, sh_degree=None, backend="cpu")
    leaves = [p.clone().requires_grad_(True) for p in params]
    r_g, a_g, _ = rasterization(*leaves, vm2, Ks.repeat(2, 1, 1), W, H, backend="cpu")
    assert r_g.requires_grad and not r_ng.requires_grad
    assert torch.equal(r_ng, r_g.detach()) and torch.equal(a_ng, a_g.detach())
    r_single, _, _ = rasterization(*params, vm2[1:], Ks, W, H, backend="cpu")
    assert torch.equal(r_single[0], r_ng[1])  # a batch of cameras renders each camera independently


def test_background_fills_empty_image_and_blends() -> None:
    T, viewmats, Ks = cam()
    bg = torch.tensor([[0.1, 0.6, 0.3]])
    params = gaussians_at([(0.0, 0.0, 2.0)], T, scale=0.1)
    renders, alphas, _ = rasterization(*params, viewmats, Ks, W, H, backgrounds=bg, backend="cpu")
    plain, _, _ = rasterization(*params, viewmats, Ks, W, H, backend="cpu")
    assert torch.allclose(renders, plain + (1 - alphas) * bg[:, None, None, :])
    assert torch.allclose(renders[0, 0, 0], bg[0])  # corner pixel is untouched by the Gaussian
    assert float(alphas[0, H // 2, W // 2, 0]) > 0.5


def test_expected_depth_of_single_gaussian_is_its_depth() -> None:
    T, viewmats, Ks = cam()
    params = gaussians_at([(0.2, 0.1, 2.5)], T, scale=0.1)
    renders, alphas, _ = rasterization(*params, viewmats, Ks, W, H, render_mode="RGB+ED", backend="cpu")
    covered = alphas[0, ..., 0] > 0.01
    assert int(covered.sum()) > 10
    assert torch.allclose(renders[0, ..., 3][covered], torch.full((int(covered.sum()),), 2.5), atol=1e-5)
    d, _, _ = rasterization(*params, viewmats, Ks, W, H, render_mode="D", backend="cpu")
    assert torch.allclose(d[0, ..., 0], 2.5 * alphas[0, ..., 0], atol=1e-5)


@pytest.mark.parametrize(
    ("field", "change"),
    [
        ("quats", lambda p: p.__setitem__(1, p[1][:, :3])),
        ("scales", lambda p: p.__setitem__(2, p[2][:-1])),
        ("opacities", lambda p: p.__setitem__(3, p[3][:, None])),
        ("colors", lambda p: p.__setitem__(4, p[4].double())),
        ("means", lambda p: p.__setitem__(0, p[0].clone().fill_(float("nan")))),
        ("colors", lambda p: p[4].__setitem__((3, 1), float("inf"))),
        ("scales", lambda p: p[2].__setitem__((0, 0), -float("inf"))),
    ],
)
def test_bad_inputs_name_the_field(field: str, change: object) -> None:
    T, viewmats, Ks = cam()
    params = random_params(10, 6, T)
    change(params)  # type: ignore[operator]
    with pytest.raises(RasterizationInputError, match=field):
        rasterization(*params, viewmats, Ks, W, H, backend="cpu")


def test_huge_finite_inputs_whose_sum_overflows_are_accepted() -> None:
    """The non-finite check's fast path (a finite sum) must not reject finite values whose sum overflows."""
    T, viewmats, Ks = cam()
    params = random_params(10, 6, T)
    params[4][:2] = 3e38  # float32 max is 3.4e38: the colour sum is inf, every element finite
    renders, _, _ = rasterization(*params, viewmats, Ks, W, H, backend="cpu")
    assert renders.shape == (1, H, W, 3)


def test_bad_options_raise() -> None:
    T, viewmats, Ks = cam()
    params = random_params(10, 6, T)
    with pytest.raises(RasterizationInputError, match="render_mode"):
        rasterization(*params, viewmats, Ks, W, H, render_mode="RGBD")
    with pytest.raises(RasterizationInputError, match="backend"):
        rasterization(*params, viewmats, Ks, W, H, backend="cuda")
    with pytest.raises(RasterizationInputError, match="Ks"):
        rasterization(*params, viewmats, Ks.repeat(2, 1, 1), W, H)
    with pytest.raises(RasterizationInputError, match="sh_degree 1"):
        rasterization(*params[:4], torch.zeros(10, 1, 3), viewmats, Ks, W, H, sh_degree=1)
    with pytest.raises(RasterizationInputError, match="backgrounds"):
        rasterization(*params, viewmats, Ks, W, H, backgrounds=torch.zeros(3))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU-only guard")
def test_gsplat_backend_is_refused_without_cuda_and_never_imported() -> None:
    T, viewmats, Ks = cam()
    params = random_params(10, 6, T)
    with pytest.raises(RuntimeError, match="CUDA"):
        rasterization(*params, viewmats, Ks, W, H, backend="gsplat")
    _, _, meta = rasterization(*params, viewmats, Ks, W, H, backend="auto")
    assert meta["backend"] == "cpu"
    assert "gsplat" not in sys.modules


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_empty_scene_renders_background_and_backpropagates(backend: str) -> None:
    _, viewmats, Ks = cam()
    means = torch.zeros(0, 3, requires_grad=True)
    params = [means, torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 3)]
    bg = torch.tensor([[0.3, 0.2, 0.1]])
    renders, alphas, meta = rasterization(*params, viewmats, Ks, W, H, backgrounds=bg, backend=backend)
    assert meta["n_isects"] == 0 and float(alphas.detach().abs().max()) == 0.0
    assert torch.equal(renders.detach(), bg[:, None, None, :].expand(1, H, W, 3))
    (renders.sum() + alphas.sum()).backward()
    assert means.grad is not None and means.grad.shape == (0, 3)


def test_gradients_are_deterministic_with_many_intersections_on_two_threads() -> None:
    """20000 Gaussians on a 40x30 image: thousands of intersections per Gaussian row. The backward of x[ids]
    (index_put_ with accumulate) summed them in a thread-dependent order on CPU; index_select's does not."""
    T, viewmats, Ks = cam()
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        grads = []
        for _ in range(4):
            params = [p.requires_grad_(True) for p in random_params(20000, 4, T)]
            renders, alphas, _ = rasterization(*params, viewmats, Ks, W, H, backend="cpu")
            (renders.square().sum() + alphas.sum()).backward()
            grads.append([p.grad for p in params])
    finally:
        torch.set_num_threads(before)
    for g in grads[1:]:
        assert all(torch.equal(a, b) for a, b in zip(grads[0], g, strict=True))
