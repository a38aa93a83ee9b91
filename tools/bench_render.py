"""Benchmark the ray-cast renderer: frames/s at 320x180 and full-frame time / bare ``cast_rays`` time.

Usage::

    .venv/bin/python tools/bench_render.py [--envs tiny small large] [--frames 40] [--antialias 1 2]

For each env, the same random free poses are timed three ways, interleaved pose by pose so that machine load
affects all three alike: ``bare`` = ``RaycastingScene.cast_rays`` on a prebuilt ray tensor; ``cast`` = ray
generation for the pose + cast; ``full`` = :meth:`Renderer.render` (rays, cast, texture lookup, shading,
depth). Medians are reported; the goal is full / bare <= 2.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np

from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.render import CameraConfig, Renderer
from pipeline.sim.scenes import build_scene


def bench_env(env: str, frames: int, antialias: int, width: int, height: int) -> dict[str, float]:
    """Time bare cast / cast with ray generation / full render on ``frames`` random poses of ``env``.

    Returns:
        Median times in ms plus scene size.
    """
    scene = build_scene(env)
    grid = OccupancyGrid.from_scene(scene, 0.18)
    r = Renderer(scene, CameraConfig(width=width, height=height, antialias=antialias))
    rng = np.random.default_rng(0)
    poses = [(*grid.sample_free(rng), rng.uniform(-np.pi, np.pi)) for _ in range(frames)]
    o3d = r._o3d
    for p in poses[:3]:  # warm-up (numba compile, caches)
        r.render_pose(*p)
    bare, cast, full = [], [], []
    for p in poses:
        T = r.camera_pose(*p)
        r.cast(T)
        rays = o3d.core.Tensor.from_numpy(r._rays)
        t0 = time.perf_counter()
        r._rs.cast_rays(rays)
        t1 = time.perf_counter()
        r.cast(T)
        t2 = time.perf_counter()
        r.render(T)
        t3 = time.perf_counter()
        bare.append(t1 - t0)
        cast.append(t2 - t1)
        full.append(t3 - t2)
    return {
        "triangles": float(len(scene.triangles)),
        "bare_ms": 1e3 * float(np.median(bare)),
        "cast_ms": 1e3 * float(np.median(cast)),
        "full_ms": 1e3 * float(np.median(full)),
    }


def main() -> None:
    """Parse arguments, run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", nargs="+", default=["tiny", "small", "large"])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--antialias", type=int, nargs="+", default=[1])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    args = ap.parse_args()
    print(
        f"renderer benchmark: {args.width}x{args.height}, {args.frames} poses per env, medians, "
        f"{os.cpu_count()} CPUs"
    )
    hdr = (
        f"{'env':<8} {'aa':>2} {'tris':>6} {'bare ms':>8} {'cast ms':>8} {'full ms':>8} {'full fps':>8} "
        f"{'full/bare':>9} {'goal<=2':>7}"
    )
    print(hdr)
    print("-" * len(hdr))
    for env in args.envs:
        for aa in args.antialias:
            m = bench_env(env, args.frames, aa, args.width, args.height)
            ratio = m["full_ms"] / m["bare_ms"]
            ok = "yes" if ratio <= 2 else "no"
            print(
                f"{env:<8} {aa:>2} {int(m['triangles']):>6} {m['bare_ms']:>8.2f} {m['cast_ms']:>8.2f} "
                f"{m['full_ms']:>8.2f} {1e3 / m['full_ms']:>8.1f} {ratio:>9.2f} {ok:>7}"
            )


if __name__ == "__main__":
    main()
