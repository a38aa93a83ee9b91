"""Benchmark of the nav library: ellipsoid distance (KD-tree pruning vs brute force), clearance map, A*,
perceptual distance batches.

Scene: N Gaussians spread through a 10 m x 10 m x 2.5 m room, linear scales log-uniform in 1-10 cm (typical
3DGS), random rotations; query points uniform in the room. Brute force is timed on fewer points (O(N) per
point) and reported per query point. Timings are medians over ``--repeat`` runs (the machine is shared).

``--queries K`` adds a pose-search run with the real CPU rasterizer (:mod:`pipeline.splat`): a textured
6 m x 6 m room of ~24k Gaussians, a DB on a 4 x 4 x 6 (x, y, yaw) lattice, K held-out views at random poses;
it prints PE-SR and the mean time per query.

Run: ``OMP_WAIT_POLICY=PASSIVE .venv/bin/python tools/bench_nav.py [--sizes 10000 100000] [--repeat 3]
[--queries 5]``
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time
from collections.abc import Callable

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np
import torch

from pipeline.nav.astar import PlannerConfig, plan_path
from pipeline.nav.clearance import ClearanceConfig, GridSpec, build_clearance_map
from pipeline.nav.ellipsoid import EllipsoidSet
from pipeline.nav.perceptual import EfficientNetPerceptual, LpipsAlex, PerceptualConfig


def _median_s(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def make_gaussians(n: int, seed: int) -> EllipsoidSet:
    """Random room-sized splat (see module docstring)."""
    rng = np.random.default_rng(seed)
    means = rng.uniform([-5.0, -5.0, 0.0], [5.0, 5.0, 2.5], (n, 3))
    quats = rng.normal(size=(n, 4))
    scales = np.exp(rng.uniform(np.log(0.01), np.log(0.10), (n, 3)))
    return EllipsoidSet.from_gaussians(means, quats, scales)


def bench_distance(sizes: list[int], repeat: int) -> None:
    print("\n## Ellipsoid distance (ms per query point)")
    print(f"{'N':>8} {'build ms':>9} {'pruned':>9} {'brute':>9} {'brute/pruned':>13} {'collide r=0.2':>14}")
    rng = np.random.default_rng(1)
    for n in sizes:
        t0 = time.perf_counter()
        ell = make_gaussians(n, 0)
        build = (time.perf_counter() - t0) * 1e3
        pts = rng.uniform([-5.0, -5.0, 0.0], [5.0, 5.0, 2.5], (2000, 3))
        few = pts[: max(10, 2_000_000 // n)]
        t_pruned = _median_s(functools.partial(ell.min_distance, pts), repeat) / len(pts) * 1e3
        t_brute = _median_s(functools.partial(ell.min_distance, few, prune=False), 1) / len(few) * 1e3
        t_coll = _median_s(functools.partial(ell.sphere_collides, pts, 0.2), repeat) / len(pts) * 1e3
        np.testing.assert_allclose(ell.min_distance(few), ell.min_distance(few, prune=False), atol=1e-12)
        ratio = t_brute / t_pruned
        print(f"{n:>8} {build:>9.1f} {t_pruned:>9.4f} {t_brute:>9.3f} {ratio:>13.0f} {t_coll:>14.4f}")


def bench_planning(n: int, repeat: int) -> None:
    print(f"\n## Clearance map + A* (N = {n}, 10 m x 10 m)")
    print(f"{'res m':>6} {'cells':>7} {'map s':>7} {'occupied':>9} {'A* s':>6} {'path m':>7}")
    rng = np.random.default_rng(2)
    # sparse clutter: most of the room free, so A* has somewhere to go
    means = rng.uniform([-5.0, -5.0, 0.0], [5.0, 5.0, 2.5], (n, 3))
    keep = (np.abs(means[:, 0]) > 4.0) | (np.abs(means[:, 1]) > 4.0) | (rng.random(n) < 0.002)
    means = means[keep]
    k = len(means)
    ell = EllipsoidSet.from_gaussians(
        means, rng.normal(size=(k, 4)), np.exp(rng.uniform(np.log(0.01), np.log(0.10), (k, 3)))
    )
    cfg = ClearanceConfig(z_min=0.1, z_max=1.0, robot_radius=0.2)
    pcfg = PlannerConfig(snap_radius=1.0)
    for res in (0.1, 0.05):
        grid = GridSpec.from_bounds(-5.0, -5.0, 5.0, 5.0, res)
        t_map = _median_s(functools.partial(build_clearance_map, ell, grid, cfg), 1)
        cmap = build_clearance_map(ell, grid, cfg)
        start, goal = (-3.5, -3.5), (3.5, 3.5)
        t_astar = _median_s(functools.partial(plan_path, cmap, start, goal, pcfg), repeat)
        plan = plan_path(cmap, start, goal, pcfg)
        occ = float(cmap.occupied.mean())
        cells = grid.nx * grid.ny
        print(f"{res:>6.2f} {cells:>7} {t_map:>7.2f} {occ:>9.2f} {t_astar:>6.2f} {plan.length:>7.2f}")


def bench_perceptual(repeat: int) -> None:
    print("\n## Perceptual distance (1 target vs a batch; ms)")
    print(f"{'metric':>22} {'size':>9} {'batch':>6} {'ms/batch':>9} {'ms/image':>9} {'ratio vs B=1':>13}")
    rng = np.random.default_rng(3)
    for size in ((128, 224), (224, 224)):
        lite = EfficientNetPerceptual(PerceptualConfig(size=size, batch_size=16))
        per_image_1 = None
        for b in (1, 8, 16):
            imgs = rng.random((b, *size, 3)).astype(np.float32)
            lite.distance(imgs[0], imgs)  # warm-up
            t = _median_s(functools.partial(lite.distance, imgs[0], imgs), repeat) * 1e3
            per_image_1 = per_image_1 or t
            print(
                f"{'EfficientNet-Lite0':>22} {str(size[0]) + 'x' + str(size[1]):>9} {b:>6} {t:>9.1f} "
                f"{t / b:>9.1f} {per_image_1 / (t / b):>13.2f}"
            )
    # LPIPS-Alex timing only (random weights built in memory; the distance values are meaningless)
    alex = LpipsAlex(size=(128, 224)).eval()
    imgs = rng.random((8, 128, 224, 3)).astype(np.float32)
    alex.distance(imgs[0], imgs)
    t = _median_s(functools.partial(alex.distance, imgs[0], imgs), repeat) * 1e3
    print(f"{'LPIPS-Alex (timing)':>22} {'128x224':>9} {8:>6} {t:>9.1f} {t / 8:>9.1f} {'':>13}")


def _textured_room(seed: int, half: float = 3.0, step: float = 0.06) -> tuple[np.ndarray, np.ndarray]:
    """Means (N, 3) and RGB colours (N, 3) of a room: 4 walls (z 0-2 m), a floor, smooth random textures."""
    rng = np.random.default_rng(seed)
    t = np.arange(-half, half + 1e-9, step)
    zs = np.arange(0.0, 2.0 + 1e-9, step)
    tt, zz = np.meshgrid(t, zs)
    parts = []
    for w in range(4):
        c = np.full(tt.size, half if w % 2 == 0 else -half)
        xyz = (
            np.column_stack([tt.ravel(), c, zz.ravel()])
            if w < 2
            else np.column_stack([c, tt.ravel(), zz.ravel()])
        )
        parts.append(xyz)
    fx, fy = np.meshgrid(t, t)
    parts.append(np.column_stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)]))
    means = np.concatenate(parts)
    freq = rng.normal(size=(6, 3)) * 5.0
    phase = rng.uniform(0, 2 * np.pi, (6, 3))
    colors = 0.5 + 0.4 * np.tanh(np.sin(means @ freq.T + phase[:, 0]) @ rng.normal(size=(6, 3)) * 0.7)
    return means, colors


def bench_posesearch(queries: int, trials: int) -> None:
    import math

    from pipeline.geometry import intrinsics_from_fov
    from pipeline.nav.camera import CameraRig
    from pipeline.nav.posesearch import PoseSearchConfig, pe_success, search_pose
    from pipeline.splat import rasterization

    print(f"\n## Pose search, real CPU rasterizer ({queries} held-out views, {trials} trials each)")
    means, colors = _textured_room(0)
    n = len(means)
    width, height = 160, 96
    K = intrinsics_from_fov(width, height, 90.0)
    rig = CameraRig.level(0.6)
    g = {
        "means": torch.tensor(means, dtype=torch.float32),
        "quats": torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        "scales": torch.full((n, 3), 0.04),
        "opacities": torch.full((n,), 0.9),
        "colors": torch.tensor(colors, dtype=torch.float32),
    }

    def render(poses: np.ndarray) -> np.ndarray:
        V = torch.tensor(rig.viewmats(poses), dtype=torch.float32)
        Ks = torch.tensor(K, dtype=torch.float32).expand(len(poses), 3, 3)
        with torch.no_grad():
            img, _, _ = rasterization(viewmats=V, Ks=Ks, width=width, height=height, backend="cpu", **g)
        return img.clamp(0, 1).numpy()

    metric = EfficientNetPerceptual(PerceptualConfig(size=(96, 160), batch_size=8))
    lattice = np.linspace(-2.0, 2.0, 4)
    db = np.array([(x, y, a) for x in lattice for y in lattice for a in np.arange(6) * math.pi / 3 - math.pi])
    render(db[:2])  # JIT warm-up
    t0 = time.perf_counter()
    db_desc = metric.descriptor(render(db))
    t_db = time.perf_counter() - t0
    rng = np.random.default_rng(5)
    gts = np.column_stack(
        [rng.uniform(-2, 2, queries), rng.uniform(-2, 2, queries), rng.uniform(-3.1, 3.1, queries)]
    )
    ok_tight, ok_loose, times = [], [], []
    for i, gt in enumerate(gts):
        t0 = time.perf_counter()
        est = search_pose(
            render(gt[None])[0], render, None, db, db_desc, PoseSearchConfig(n_trials=trials, seed=i), metric
        )
        times.append(time.perf_counter() - t0)
        ok_tight.append(pe_success(est, gt, 0.3, 15.0))
        ok_loose.append(pe_success(est, gt, 0.5, 30.0))
    print(f"{'N gauss':>8} {'DB':>4} {'DB s':>6} {'PE-SR 0.3m/15':>14} {'PE-SR 0.5m/30':>14} {'s/query':>8}")
    print(
        f"{n:>8} {len(db):>4} {t_db:>6.1f} {np.mean(ok_tight):>14.2f} {np.mean(ok_loose):>14.2f} "
        f"{np.mean(times):>8.1f}"
    )


def main() -> None:
    """Parse arguments and print the tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--queries", type=int, default=0, help="pose-search queries (0 = skip)")
    ap.add_argument("--trials", type=int, default=120, help="pose-search trials per query")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    bench_distance(args.sizes, args.repeat)
    bench_planning(max(args.sizes), args.repeat)
    bench_perceptual(args.repeat)
    if args.queries:
        bench_posesearch(args.queries, args.trials)


if __name__ == "__main__":
    main()
