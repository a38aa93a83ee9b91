"""Benchmark of the 3DGS training loop, render helper and PLY checkpoints (CPU).

Prints a table: training ms/iteration (train() with MCMC, full loss, Adam, strategy) vs a bare rasterizer
forward+backward on the same scene, render() ms/view vs a bare rasterization() call, and PLY / compact sizes
and times. Run: ``OMP_WAIT_POLICY=PASSIVE .venv/bin/python tools/bench_splat_train.py [--n 20000]``.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np
import torch

from pipeline.geometry import intrinsics_from_fov, look_at
from pipeline.splat.model import GaussianModel, activate, render, rgb_to_sh0, sh0_to_rgb
from pipeline.splat.ply import read_ply, storage_report, write_ply
from pipeline.splat.rasterize import rasterization
from pipeline.splat.train import TrainConfig, train


def make_scene(n: int, w: int, h: int, n_cams: int, sh_degree: int, seed: int = 0):
    """A random ground-truth splat, its renders from a ring of cameras (90 deg hfov) and noisy init points."""
    g = torch.Generator().manual_seed(seed)
    k = (sh_degree + 1) ** 2
    gt = GaussianModel(
        means=torch.rand(n, 3, generator=g) * 4 - 2,
        log_scales=torch.log(0.02 + 0.04 * torch.rand(n, 3, generator=g)),
        quats=torch.randn(n, 4, generator=g),
        opacity_logits=torch.full((n,), 1.0),
        sh0=rgb_to_sh0(torch.rand(n, 3, generator=g))[:, None],
        shN=torch.randn(n, k - 1, 3, generator=g) * 0.05,
    )
    K = intrinsics_from_fov(w, h, 90.0).astype(np.float32)
    vms = np.stack(
        [
            np.linalg.inv(look_at(np.array([6 * math.cos(a), 6 * math.sin(a), 1.0]), np.zeros(3)))
            for a in np.linspace(0, 2 * math.pi, n_cams, endpoint=False)
        ]
    ).astype(np.float32)
    Ks = np.repeat(K[None], n_cams, 0)
    imgs, _ = render(gt, vms, Ks, w, h, backend="cpu")
    images = (imgs.numpy() * 255 + 0.5).astype(np.uint8)
    rng = np.random.default_rng(seed)
    xyz = gt.means.numpy() + rng.normal(0, 0.05, (n, 3))
    rgb = sh0_to_rgb(gt.sh0[:, 0]).clamp(0, 1).numpy()
    return gt, images, vms, Ks, xyz, rgb


def _median_ms(fn: Callable[[], object], reps: int) -> float:
    """Median milliseconds of ``reps`` calls of ``fn`` after one untimed warm-up call."""
    ts = []
    for _ in range(reps + 1):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1000 * float(np.median(ts[1:]))


def _bare_rasterize(a: dict, vm: torch.Tensor, K: torch.Tensor, w: int, h: int, sh_degree: int) -> torch.Tensor:
    """One view of activated parameters ``a`` through :func:`rasterization` itself (no render() helper)."""
    out, _, _ = rasterization(
        a["means"], a["quats"], a["scales"], a["opacities"], a["colors"], vm[None], K[None], w, h,
        sh_degree=sh_degree, backend="cpu",
    )
    return out


def bare_fwd_bwd_ms(model: GaussianModel, vm: np.ndarray, K: np.ndarray, w: int, h: int, reps: int) -> float:
    params = {k: v.clone().requires_grad_(True) for k, v in model.tensors().items()}
    vmt, kt = torch.from_numpy(vm), torch.from_numpy(K)

    def step() -> None:
        a = activate(params, model.sh_degree)
        _bare_rasterize(a, vmt, kt, w, h, model.sh_degree).abs().mean().backward()

    return _median_ms(step, reps)


def bare_render_ms(model: GaussianModel, vm: np.ndarray, K: np.ndarray, w: int, h: int, reps: int) -> float:
    a = model.activated()
    vmt, kt = torch.from_numpy(vm), torch.from_numpy(K)
    with torch.no_grad():
        return _median_ms(lambda: _bare_rasterize(a, vmt, kt, w, h, a["sh_degree"]), reps)


def helper_render_ms(
    model: GaussianModel | dict, vm: np.ndarray, K: np.ndarray, w: int, h: int, reps: int
) -> float:
    return _median_ms(lambda: render(model, vm, K, w, h, backend="cpu"), reps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--sh-degree", type=int, default=3)
    args = ap.parse_args()
    w, h = args.width, args.height
    torch.manual_seed(0)
    gt, images, vms, Ks, xyz, rgb = make_scene(args.n, w, h, 9, args.sh_degree)
    reps = 5
    # Warm up numba JIT.
    bare_fwd_bwd_ms(gt, vms[1], Ks[1], w, h, 1)
    fb = bare_fwd_bwd_ms(gt, vms[1], Ks[1], w, h, reps)
    cfg = TrainConfig(
        iterations=args.iters,
        sh_degree=args.sh_degree,
        sh_degree_interval=1,
        strategy="mcmc",
        cap_max=args.n,
        refine_start_iter=0,
        refine_every=10,
        backend="cpu",
        holdout_every=8,
    )
    res = train(images, vms, Ks, xyz, rgb, cfg)
    train_ms = 1000 * res.elapsed_s / args.iters
    fb_trained = bare_fwd_bwd_ms(res.model, vms[1], Ks[1], w, h, reps)
    br = bare_render_ms(res.model, vms[1], Ks[1], w, h, reps)
    hr = helper_render_ms(res.model, vms[1], Ks[1], w, h, reps)
    hp = helper_render_ms(res.model.activated(), vms[1], Ks[1], w, h, reps)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "m.ply"
        t = time.perf_counter()
        write_ply(res.model, p)
        t_w = 1000 * (time.perf_counter() - t)
        t = time.perf_counter()
        read_ply(p)
        t_r = 1000 * (time.perf_counter() - t)
    rep = storage_report(res.model)
    print(
        f"N={args.n} Gaussians, {w}x{h}, SH degree {args.sh_degree}, torch threads {torch.get_num_threads()}"
    )
    print(f"{'measure':<44}{'ms':>10}{'ratio':>10}")
    print(f"{'bare rasterize fwd+bwd, ground-truth model':<44}{fb:>10.1f}{'':>10}")
    print(f"{'bare rasterize fwd+bwd, trained model':<44}{fb_trained:>10.1f}{1.0:>10.2f}")
    print(
        f"{'train() per iteration (MCMC, L1+SSIM, Adam)':<44}{train_ms:>10.1f}{train_ms / fb_trained:>10.2f}"
    )
    print(f"{'bare rasterization() no_grad':<44}{br:>10.1f}{1.0:>10.2f}")
    print(f"{'render() helper':<44}{hr:>10.1f}{hr / br:>10.2f}")
    print(f"{'render() helper, pre-activated dict':<44}{hp:>10.1f}{hp / br:>10.2f}")
    rows = res.curve[2:]
    ph = {
        k: float(np.median([r[k] for r in rows]))
        for k in ("t_render_ms", "t_loss_ms", "t_backward_ms", "t_update_ms")
    }
    tot = sum(ph.values())
    for k, v in ph.items():
        print(f"{'  train phase ' + k + ' (median)':<44}{v:>10.1f}{v / tot:>10.2f}")
    print(f"{'write_ply':<44}{t_w:>10.1f}")
    print(f"{'read_ply':<44}{t_r:>10.1f}")
    print(
        f"PLY {rep.ply_bytes / 1e6:.2f} MB ({rep.ply_bytes_per_gaussian} B/Gaussian), compact "
        f"{rep.compact_bytes / 1e6:.2f} MB, ratio {rep.compression_ratio:.2f}"
    )
    print(
        f"held-out PSNR after {args.iters} its: {res.eval['initial_psnr']:.2f} -> {res.eval['psnr']:.2f} dB"
    )


if __name__ == "__main__":
    main()
