"""``cpu`` backend vs the pure-torch oracle: forward values and gradients on small random scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.geometry import camera_pose
from pipeline.splat import rasterization

PARAM_NAMES = ("means", "quats", "scales", "opacities", "colors")


def random_scene(
    n: int,
    seed: int,
    sh_degree: int | None,
    n_cams: int = 1,
    dtype: torch.dtype = torch.float32,
    opaque: bool = False,
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Gaussians scattered in front of ``n_cams`` slightly different cameras (world z-up, robot-style).

    ``opaque`` makes large, nearly opaque Gaussians so that many pixels terminate early.
    """
    g = torch.Generator().manual_seed(seed)
    # Cameras at the origin region looking along +x (world), 0.5 m high.
    poses = [camera_pose(0.1 * c, -0.05 * c, 0.08 * c, 0.5) for c in range(n_cams)]
    viewmats = torch.from_numpy(np.stack([np.linalg.inv(p) for p in poses])).to(dtype)
    depth = 1.0 + 4.0 * torch.rand(n, generator=g)
    lateral = (torch.rand(n, generator=g) * 2 - 1) * depth * 0.9
    up = 0.5 + (torch.rand(n, generator=g) * 2 - 1) * depth * 0.7
    means = torch.stack([depth, lateral, up], dim=-1)
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(math.log(0.02) + math.log(6.0) * torch.rand(n, 3, generator=g))
    opac = 0.05 + 0.9 * torch.rand(n, generator=g)
    if opaque:
        scales = scales * 3.0
        opac = 0.9 + 0.099 * torch.rand(n, generator=g)
    if sh_degree is None:
        colors = torch.rand(n, 3, generator=g)
    else:
        colors = torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g) * 0.4
    params = [t.to(dtype).requires_grad_(True) for t in (means, quats, scales, opac, colors)]
    return params, viewmats


def intrinsics(width: int, height: int, n_cams: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    f = 0.6 * width
    K = torch.tensor(
        [[f, 0.0, width / 2 + 0.3], [0.0, f * 1.05, height / 2 - 0.2], [0.0, 0.0, 1.0]], dtype=dtype
    )
    return K[None].repeat(n_cams, 1, 1)


def render_and_grad(
    backend: str,
    params: list[torch.Tensor],
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    **kw: object,
) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor], dict]:
    renders, alphas, meta = rasterization(*params, viewmats, Ks, width, height, backend=backend, **kw)  # type: ignore[arg-type]
    g = torch.Generator().manual_seed(123)
    w_r = torch.rand(renders.shape, generator=g, dtype=renders.dtype) - 0.3
    w_a = torch.rand(alphas.shape, generator=g, dtype=alphas.dtype) - 0.3
    loss = (renders * w_r).sum() + (alphas * w_a).sum()
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    out = [torch.zeros_like(p) if gr is None else gr for p, gr in zip(params, grads, strict=True)]
    return renders.detach(), alphas.detach(), out, meta


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


CASES = [
    # (n, width, height, sh_degree, n_cams, render_mode, background[, opaque])
    (300, 64, 48, None, 1, "RGB", False),
    (300, 64, 48, 1, 1, "RGB+D", True, True),
    (250, 32, 24, 0, 1, "RGB", True),
    (300, 64, 48, 1, 2, "RGB+D", True),
    (200, 48, 32, 1, 1, "RGB+ED", False),
    (200, 40, 30, None, 1, "D", False),
    (200, 40, 30, 0, 2, "ED", False),
]


@pytest.mark.parametrize(
    "case",
    CASES,
    ids=[
        f"{c[0]}g-{c[1]}x{c[2]}-sh{c[3]}-{c[4]}cam-{c[5]}-bg{c[6]}{'-opaque' if len(c) > 7 else ''}"
        for c in CASES
    ],
)
def test_cpu_matches_torch_forward_and_gradients(case: tuple) -> None:
    n, width, height, sh_degree, n_cams, mode, with_bg = case[:7]
    opaque = len(case) > 7 and case[7]
    params, viewmats = random_scene(n, seed=n + width, sh_degree=sh_degree, n_cams=n_cams, opaque=opaque)
    Ks = intrinsics(width, height, n_cams)
    kw: dict = {"sh_degree": sh_degree, "render_mode": mode}
    if with_bg:
        kw["backgrounds"] = torch.tensor([[0.2, 0.5, 0.9]]).repeat(n_cams, 1)
    r_ref, a_ref, g_ref, m_ref = render_and_grad("torch", params, viewmats, Ks, width, height, **kw)
    r_cpu, a_cpu, g_cpu, m_cpu = render_and_grad("cpu", params, viewmats, Ks, width, height, **kw)
    assert m_ref["n_isects"] == m_cpu["n_isects"] > n // 2  # the scene is really in view
    assert float(a_ref.max()) > 0.9  # some pixels are (nearly) opaque: early termination is exercised
    assert torch.allclose(a_cpu, a_ref, rtol=0.0, atol=1e-5)
    if mode.startswith("RGB"):
        assert torch.allclose(r_cpu[..., :3], r_ref[..., :3], rtol=0.0, atol=1e-5)
    if mode != "RGB":
        d_ref, d_cpu = r_ref[..., -1], r_cpu[..., -1]
        assert float(d_ref.max()) > 0.5
        if mode.endswith("ED"):  # expected depth is ill-conditioned where alpha ~ 0: compare covered pixels
            covered = a_ref[..., 0] > 0.05
            assert bool(covered.any())
            d_ref, d_cpu = d_ref[covered], d_cpu[covered]
        assert float(((d_cpu - d_ref).abs() / d_ref.abs().clamp_min(1.0)).max()) < 1e-5
    for name, gc, gr in zip(PARAM_NAMES, g_cpu, g_ref, strict=True):
        if name == "colors" and mode in ("D", "ED"):
            assert float(gr.abs().max()) == 0.0 and float(gc.abs().max()) == 0.0
            continue
        assert float(gr.norm()) > 0.0, name
        assert rel(gc, gr) < 1e-4, f"{name}: relative gradient error {rel(gc, gr):.2e}"


def test_cpu_matches_torch_float64_to_machine_precision() -> None:
    params, viewmats = random_scene(150, seed=7, sh_degree=1, n_cams=1, dtype=torch.float64)
    Ks = intrinsics(32, 24, 1, torch.float64)
    r_ref, a_ref, g_ref, _ = render_and_grad(
        "torch", params, viewmats, Ks, 32, 24, sh_degree=1, render_mode="RGB+D"
    )
    r_cpu, a_cpu, g_cpu, _ = render_and_grad(
        "cpu", params, viewmats, Ks, 32, 24, sh_degree=1, render_mode="RGB+D"
    )
    assert r_cpu.dtype == torch.float64
    assert torch.allclose(r_cpu, r_ref, rtol=0.0, atol=1e-11)
    assert torch.allclose(a_cpu, a_ref, rtol=0.0, atol=1e-11)
    for name, gc, gr in zip(PARAM_NAMES, g_cpu, g_ref, strict=True):
        assert rel(gc, gr) < 1e-9, f"{name}: relative gradient error {rel(gc, gr):.2e}"


def test_means2d_gradient_is_retained_and_matches() -> None:
    params, viewmats = random_scene(200, seed=3, sh_degree=None)
    Ks = intrinsics(32, 24, 1)
    out = {}
    for backend in ("torch", "cpu"):
        renders, alphas, meta = rasterization(*params, viewmats, Ks, 32, 24, backend=backend)
        (renders.sum() + alphas.sum()).backward()
        out[backend] = meta["means2d"].grad
        for p in params:
            p.grad = None
    assert out["cpu"] is not None and out["cpu"].shape == (1, 200, 2)
    assert float(out["torch"].norm()) > 0.0
    assert rel(out["cpu"], out["torch"]) < 1e-4


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("sh_degree", [None, 0, 1, 2, 3])
def test_numba_projection_matches_torch_projection(sh_degree: int | None, dtype: torch.dtype) -> None:
    """The cpu backend's numba projection + SH kernels against the torch oracle (values and gradients)."""
    from pipeline.splat._cpu import project_cpu
    from pipeline.splat._project import project_gaussians, sh_colors

    params, viewmats = random_scene(300, seed=11, sh_degree=sh_degree, n_cams=2, dtype=dtype)
    means, quats, scales, opac, colors = params
    # A few placeholders: behind the camera, and a near-degenerate quaternion; larger SH coefficients so that
    # some colours hit the clamp at 0.
    with torch.no_grad():
        colors *= 4.0
        means[:3] = -means[:3]
        quats[3] = torch.tensor([1e-13, 0.0, 0.0, 0.0], dtype=dtype)
    Ks = intrinsics(64, 48, 2, dtype)
    coeffs = colors if sh_degree is not None else None
    p_cpu, c_cpu = project_cpu(
        means, quats, scales, opac, coeffs, viewmats, Ks, sh_degree, 64, 48, 0.01, 1e10, 0.3, 16
    )
    p_ref = project_gaussians(means, quats, scales, opac, viewmats, Ks, 64, 48, 0.01, 1e10, 0.3, 16)
    c_ref = sh_colors(sh_degree, colors, means, viewmats) if sh_degree is not None else None
    assert not bool(p_ref.visible[:, :3].any()) and bool(p_ref.visible.sum() > 300)
    for name in ("visible", "radii", "tile_rects"):
        assert torch.equal(getattr(p_cpu, name), getattr(p_ref, name)), name
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for name in ("means2d", "conics", "depths", "extents"):
        a, b = getattr(p_cpu, name), getattr(p_ref, name)
        assert rel(a.detach(), b.detach()) < tol, name
    outs_cpu = [p_cpu.means2d, p_cpu.conics, p_cpu.depths]
    outs_ref = [p_ref.means2d, p_ref.conics, p_ref.depths]
    if sh_degree is not None:
        assert c_cpu is not None and c_ref is not None
        assert float((c_cpu - c_ref).detach().abs().max()) < tol
        assert bool((c_ref == 0).any())  # the clamp at 0 is exercised
        outs_cpu.append(c_cpu)
        outs_ref.append(c_ref)
    g = torch.Generator().manual_seed(5)
    ws = [torch.randn(o.shape, generator=g, dtype=dtype) for o in outs_ref]
    loss_cpu = sum((o * w).sum() for o, w in zip(outs_cpu, ws, strict=True))
    loss_ref = sum((o * w).sum() for o, w in zip(outs_ref, ws, strict=True))
    grads_cpu = torch.autograd.grad(loss_cpu, params, allow_unused=True)
    grads_ref = torch.autograd.grad(loss_ref, params, allow_unused=True)
    gtol = 1e-5 if dtype == torch.float32 else 1e-12
    for name, gc, gr in zip(PARAM_NAMES, grads_cpu, grads_ref, strict=True):
        if name == "opacities" or (name == "colors" and sh_degree is None):
            assert gc is None and gr is None, name
            continue
        assert gc is not None and gr is not None and float(gr.norm()) > 0.0, name
        assert rel(gc, gr) < gtol, f"{name}: relative gradient error {rel(gc, gr):.2e}"


def test_cpu_backend_with_camera_gradients_uses_the_torch_projection() -> None:
    """Viewmats requiring grad: the cpu backend still returns their gradient (torch projection path)."""
    params, viewmats = random_scene(200, seed=2, sh_degree=1)
    Ks = intrinsics(32, 24, 1)
    grads = {}
    for backend in ("torch", "cpu"):
        vm = viewmats.clone().requires_grad_(True)
        renders, alphas, _ = rasterization(*params, vm, Ks, 32, 24, sh_degree=1, backend=backend)
        (renders.sum() + alphas.sum()).backward()
        assert vm.grad is not None
        grads[backend] = vm.grad
        for p in params:
            p.grad = None
    assert float(grads["torch"].norm()) > 0.0
    assert rel(grads["cpu"], grads["torch"]) < 1e-4


def test_cpu_backend_bytes_do_not_depend_on_numba_thread_count() -> None:
    """Same inputs -> bit-identical renders and gradients, with 1 numba thread and with the default pool."""
    import numba

    params, viewmats = random_scene(3000, seed=9, sh_degree=3, n_cams=2)
    Ks = intrinsics(64, 48, 2)
    before = numba.get_num_threads()
    runs = []
    try:
        for threads in (1, before, before):
            numba.set_num_threads(threads)
            r, a, g, meta = render_and_grad("cpu", params, viewmats, Ks, 64, 48, sh_degree=3, render_mode="RGB+D")
            runs.append([r, a, *g, meta["means2d"].detach(), meta["conics"].detach(), meta["radii"]])
    finally:
        numba.set_num_threads(before)
    for other in runs[1:]:
        for x, y in zip(runs[0], other, strict=True):
            assert x.dtype == y.dtype and x.numpy().tobytes() == y.numpy().tobytes()


def test_the_compositing_exp_matches_libm_within_an_ulp_or_so() -> None:
    """The forward kernel's vectorisable exp(-s) (:func:`pipeline.splat._cpu_kernels._exp_neg`) over the sigma
    range it sees, [0, 6]: float32 within 1.5 ulp of the exact value, float64 within 1e-13 relative."""
    import numba

    from pipeline.splat._cpu_kernels import _exp_neg

    @numba.njit
    def ev(s: np.ndarray) -> np.ndarray:
        out = np.empty_like(s)
        for i in range(s.shape[0]):
            out[i] = _exp_neg(s[i])
        return out

    for dtype, tol in ((np.float32, 1.5 * np.finfo(np.float32).eps), (np.float64, 1e-13)):
        s = np.linspace(0.0, 6.0, 60001).astype(dtype)
        got = ev(s)
        assert got.dtype == dtype
        exact = np.exp(-s.astype(np.float64))
        assert np.max(np.abs(got.astype(np.float64) - exact) / exact) < tol, dtype
