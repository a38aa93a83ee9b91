"""Benchmark of the CPU rasterizer backends: forward + backward ms per iteration, ``torch`` vs ``cpu``.

Random scene of N Gaussians spread through the view frustum (depth 1.5-8 m, scales 1-6 cm, 90 deg hfov),
loss = sum of a fixed random weighting of the RGB image and alpha, so every output receives gradient.
Warm-up iterations (numba JIT / disk-cache load) are excluded; the table reports the median over iterations
(and the ratio of the fastest iterations, which is less sensitive to other processes on a shared machine).

Run: ``OMP_WAIT_POLICY=PASSIVE .venv/bin/python tools/bench_raster.py [--n 20000] [--iters 3]``
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numba
import torch

from pipeline.geometry import intrinsics_from_fov
from pipeline.splat import rasterization

Scene = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def make_scene(n: int, seed: int) -> Scene:
    """Random Gaussians in front of an identity camera.

    Args:
        n: number of Gaussians.
        seed: RNG seed.

    Returns:
        ``(means (n, 3), quats (n, 4), scales (n, 3), opacities (n,), sh (n, 4, 3))`` float32.
    """
    g = torch.Generator().manual_seed(seed)
    z = 1.5 + 6.5 * torch.rand(n, generator=g)
    x = (torch.rand(n, generator=g) * 2 - 1) * z * 1.05
    y = (torch.rand(n, generator=g) * 2 - 1) * z * 0.6
    means = torch.stack([x, y, z], dim=-1)
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(math.log(0.01) + (math.log(0.06) - math.log(0.01)) * torch.rand(n, 3, generator=g))
    opac = 0.05 + 0.9 * torch.rand(n, generator=g)
    sh = torch.randn(n, 4, 3, generator=g) * 0.3
    return means, quats, scales, opac, sh


def bench(
    backend: str, params: Scene, width: int, height: int, iters: int
) -> tuple[float, float, float, float, int]:
    """Forward and backward milliseconds of one backend.

    Args:
        backend: rasterization backend.
        params: scene from :func:`make_scene`.
        width: image width.
        height: image height.
        iters: timed iterations (one extra warm-up is excluded).

    Returns:
        ``(median forward ms, median backward ms, fastest forward + backward ms, median process CPU ms of
        forward + backward (all threads), n_isects)``.
    """
    m, q, s, o, c = (p.clone().requires_grad_(True) for p in params)
    leaves = [m, q, s, o, c]
    K = torch.from_numpy(intrinsics_from_fov(width, height, 90.0)).float()[None]
    V = torch.eye(4)[None]
    w = torch.rand(1, height, width, 3, generator=torch.Generator().manual_seed(1))
    fw: list[float] = []
    bw: list[float] = []
    cpu_ms: list[float] = []
    n_isects = 0
    for it in range(iters + 1):
        c0 = time.process_time()
        t0 = time.perf_counter()
        img, alpha, meta = rasterization(m, q, s, o, c, V, K, width, height, sh_degree=1, backend=backend)
        loss = (img * w).sum() + alpha.sum()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        c2 = time.process_time()
        for p in leaves:
            p.grad = None
        n_isects = meta["n_isects"]
        if it > 0:
            fw.append(1e3 * (t1 - t0))
            bw.append(1e3 * (t2 - t1))
            cpu_ms.append(1e3 * (c2 - c0))
    best = min(f + b for f, b in zip(fw, bw, strict=True))
    return statistics.median(fw), statistics.median(bw), best, statistics.median(cpu_ms), n_isects


def bench_render(params: Scene, width: int, height: int, iters: int, n_views: int) -> float:
    """Median milliseconds per view of no-grad batched rendering with the ``cpu`` backend."""
    K = torch.from_numpy(intrinsics_from_fov(width, height, 90.0)).float()[None].expand(n_views, 3, 3)
    V = torch.eye(4)[None].repeat(n_views, 1, 1)
    V[:, 0, 3] = torch.linspace(-0.3, 0.3, n_views)
    ts = []
    with torch.no_grad():
        for it in range(iters + 1):
            t0 = time.perf_counter()
            rasterization(*params, V, K, width, height, sh_degree=1, backend="cpu")
            if it > 0:
                ts.append(1e3 * (time.perf_counter() - t0) / n_views)
    return statistics.median(ts)


def main() -> None:
    """Print the benchmark table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--sizes", default="160x120,320x180")
    ap.add_argument("--skip-torch", action="store_true")
    ap.add_argument("--threads", type=int, default=0, help="torch and numba threads (0 = leave defaults)")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
        numba.set_num_threads(args.threads)
    params = make_scene(args.n, 0)
    print(
        f"N={args.n} Gaussians, SH degree 1, tile 16, torch threads {torch.get_num_threads()}, numba threads "
        f"{numba.get_num_threads()}, median of {args.iters} iterations after 1 warm-up; wall-clock ms unless "
        f"noted; 'CPU-time ratio' compares process CPU time (less sensitive to other load on the machine)"
    )
    print(
        "| image | isects | torch fwd | torch bwd | torch f+b | cpu fwd | cpu bwd | cpu f+b | ratio (median) "
        "| ratio (fastest) | CPU-time ratio | cpu render, no grad, 8 views/call |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes.split(","):
        width, height = (int(v) for v in size.split("x"))
        cf, cb, c_best, c_cpu, n_isects = bench("cpu", params, width, height, args.iters)
        rend = bench_render(params, width, height, args.iters, 8)
        if args.skip_torch:
            tf = tb = t_best = t_cpu = float("nan")
        else:
            tf, tb, t_best, t_cpu, _ = bench("torch", params, width, height, args.iters)
        print(
            f"| {width}x{height} | {n_isects} | {tf:.0f} ms | {tb:.0f} ms | {tf + tb:.0f} ms | {cf:.1f} ms | "
            f"{cb:.1f} ms | {cf + cb:.1f} ms | {(tf + tb) / (cf + cb):.1f}x | {t_best / c_best:.1f}x "
            f"| {t_cpu / c_cpu:.1f}x | {rend:.1f} ms/view |"
        )


if __name__ == "__main__":
    main()
