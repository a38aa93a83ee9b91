"""Milliseconds per call of each cpu-rasterizer kernel in one forward + backward, 20,000 Gaussians at 320x180.

The scene is ``tools/bench_raster.py``'s; the kernels are timed by wrapping the names ``pipeline.splat._cpu``
calls. Median of 10 iterations after 2 warm-ups.

Run: ``OMP_WAIT_POLICY=PASSIVE .venv/bin/python datasets/results/raster-fwd-2026-12-25/profile.py``
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numba
import torch

import pipeline.splat._cpu as cpu
from pipeline.geometry import intrinsics_from_fov
from pipeline.splat import rasterization

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "tools"))
from bench_raster import make_scene  # noqa: E402

KERNELS = ("project_fwd", "bin_gaussians_by_camera", "raster_fwd", "raster_bwd", "scatter_isect_grads", "project_bwd")
timings: dict[str, list[float]] = {}


def timed(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` that appends its wall seconds to ``timings[name]``."""

    def call(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        timings.setdefault(name, []).append(time.perf_counter() - t0)
        return out

    return call


def main() -> None:
    """Print the per-kernel table."""
    for name in KERNELS:
        setattr(cpu, name, timed(name, getattr(cpu, name)))
    width, height = 320, 180
    m, q, s, o, c = (p.clone().requires_grad_(True) for p in make_scene(20000, 0))
    leaves = [m, q, s, o, c]
    K = torch.from_numpy(intrinsics_from_fov(width, height, 90.0)).float()[None]
    V = torch.eye(4)[None]
    w = torch.rand(1, height, width, 3, generator=torch.Generator().manual_seed(1))
    total: list[float] = []
    for it in range(12):
        if it == 2:
            timings.clear()
            total.clear()
        t0 = time.perf_counter()
        img, alpha, _ = rasterization(m, q, s, o, c, V, K, width, height, sh_degree=1, backend="cpu")
        ((img * w).sum() + alpha.sum()).backward()
        total.append(time.perf_counter() - t0)
        for p in leaves:
            p.grad = None
    med = 1e3 * statistics.median(total)
    print(f"numba threads {numba.get_num_threads()}; forward + backward {med:.1f} ms")
    kern = 0.0
    for name in KERNELS:
        ms = 1e3 * statistics.median(timings[name])
        kern += ms
        print(f"| {name} | {ms:.2f} ms |")
    print(f"| torch ops and the rest | {med - kern:.2f} ms |")


if __name__ == "__main__":
    main()
