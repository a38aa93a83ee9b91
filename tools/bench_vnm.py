"""Benchmark of the VNM library: control-step time (NoMaD + MPPI) and training throughput, on CPU threads.

Usage::

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python tools/bench_vnm.py [--threads 1,2] [--ticks 10] [--radius 4]
        [--samples 8] [--train-steps 3] [--batch 16] [--configs lite,small] [--lanes 1,2,4,8,16]

Prints one table: per configuration and torch thread count, the median time of a full ``Navigator.step``
(context queue, windowed localisation over 2 radius + 1 targets, DDPM sampling of 8 waypoint sets, MPPI), its
parts, the ratio to the 100 ms goal, the wall-clock ratio to the first thread count, and training samples/s.
Each time is given as wall clock and as CPU time / threads (what the step would take on otherwise idle cores;
the wall clock is inflated when other jobs share the cores).
A second table compares the waypoint sampling of several episodes batched together (``rollout.lanes``): the
time per lane and tick, and its speed-up over the first lane count.
Synthetic images; weights are random (speed does not depend on them). For ``lite`` the frozen trunk's features
are computed once per training frame before the first step (not in samples/s) and once per target and per
camera frame in the navigator (in the control step).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import replace

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np
import torch

from pipeline.vnm.dataset import Trajectory
from pipeline.vnm.diffusion import DDPMScheduler
from pipeline.vnm.model import NomadConfig, build_model_seeded, count_parameters
from pipeline.vnm.mppi import MPPI
from pipeline.vnm.navigate import Navigator, NavigatorConfig, sample_lanes
from pipeline.vnm.train import TrainConfig, train

GOAL_MS = 100.0


def synthetic_trajectory(n: int, h: int, w: int, seed: int) -> Trajectory:
    """Random-texture frames along a gentle curve (speed benchmark input only)."""
    rng = np.random.default_rng(seed)
    imgs = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    t = np.arange(n) * 0.5
    poses = np.stack([0.25 * t, 0.2 * np.sin(t / 4), 0.05 * np.cos(t / 4)], axis=1)
    return Trajectory(imgs, poses, metric_waypoint_spacing=0.125, name=f"bench{seed}")


def timed(fn: Callable[[], object], n: int) -> tuple[float, float]:
    """Median wall ms and mean CPU ms / threads of ``fn`` over ``n`` calls."""
    walls = []
    c0 = time.process_time()
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
    cpu = (time.process_time() - c0) / n / torch.get_num_threads()
    return statistics.median(walls) * 1e3, cpu * 1e3


def time_control(cfg: NomadConfig, ticks: int, radius: int, samples: int) -> dict[str, tuple[float, float]]:
    """Times of Navigator.step and of its parts."""
    model = build_model_seeded(cfg, 0).eval()
    traj = synthetic_trajectory(40, 180, 320, 0)
    nav = Navigator(
        model, traj.images[::2], NavigatorConfig(radius=radius, num_samples=samples), start_node=10
    )
    obs = traj.images[20]
    nav.step(obs)  # warm-up
    nav.step(obs)
    out = {"step": timed(lambda: nav.step(obs), ticks)}
    q = torch.cat(list(nav.queue), dim=0)[None]
    conds, _ = nav._distances(q, 10 - radius, 10 + radius + 1)
    out["localise"] = timed(lambda: nav._distances(q, 10 - radius, 10 + radius + 1), ticks)
    out["sample"] = timed(lambda: nav.sample_waypoints(conds[0], 0), ticks)
    mppi = MPPI(nav.cfg.mppi)
    wp = np.stack([np.arange(1, 9) * 0.1, np.zeros(8)], axis=1)
    out["mppi"] = timed(lambda: mppi.command(wp), ticks)
    return out


def time_lanes(cfg: NomadConfig, lanes: list[int], ticks: int, samples: int) -> dict[int, tuple[float, float]]:
    """Per-lane times of :func:`sample_lanes` (one network batch of ``lanes`` x ``samples`` rows)."""
    model = build_model_seeded(cfg, 0).eval()
    sched = DDPMScheduler(cfg.num_diffusion_iters)
    out = {}
    for n in lanes:
        conds = torch.randn(n, cfg.encoding_size)
        seeds = list(range(n))
        sample_lanes(model, sched, conds, seeds, samples, 0.125)  # warm-up
        wall, cpu = timed(lambda c=conds, s=seeds: sample_lanes(model, sched, c, s, samples, 0.125), ticks)
        out[n] = (wall / n, cpu / n)
    return out


def time_training(cfg: NomadConfig, steps: int, batch: int) -> tuple[float, float]:
    """Training samples/s (wall, CPU-equivalent) after one warm-up step."""
    trajs = [synthetic_trajectory(40, 60, 80, s) for s in range(2)]
    tc = TrainConfig(model=cfg, steps=steps + 1, batch_size=batch, warmup_steps=1)
    stamps: list[tuple[float, float]] = []
    train(trajs, tc, on_step=lambda _row: stamps.append((time.perf_counter(), time.process_time())))
    wall = stamps[-1][0] - stamps[0][0]
    cpu = (stamps[-1][1] - stamps[0][1]) / torch.get_num_threads()
    return batch * steps / wall, batch * steps / cpu


def main() -> None:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description="VNM control-step and training benchmark")
    ap.add_argument("--threads", default="1,2", help="torch thread counts to compare, comma-separated")
    ap.add_argument("--configs", default="", help="subset of: full, small, small96, lite, lite-corr (default all)")
    ap.add_argument("--ticks", type=int, default=10)
    ap.add_argument("--radius", type=int, default=4)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--train-steps", type=int, default=3)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lanes", default="1,2,4,8,16",
                    help="lane counts of the batched waypoint sampling to compare (rollout.lanes), comma-separated")
    args = ap.parse_args()
    threads = [int(t) for t in args.threads.split(",") if t.strip()]
    configs = {
        "full": ("full (nomad.yaml, 96x96)", NomadConfig()),
        "small": ("small (64x64)", NomadConfig.small()),
        "small96": ("small @ 96x96", replace(NomadConfig.small(), image_size=(96, 96))),
        "lite": ("lite (frozen Lite0, 112x64)", NomadConfig.lite()),
        "lite-corr": ("lite-corr (the shipped checkpoint's)", NomadConfig.lite_corr()),
    }
    chosen = [c.strip() for c in args.configs.split(",") if c.strip()] or list(configs)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"torch {torch.__version__}, load average {load:.1f}, window {2 * args.radius + 1} targets, "
        f"{args.samples} samples x 10 DDPM steps, MPPI 512 x 8; cells: wall / CPU-per-thread"
    )
    print(
        f"| config | threads | params (M) | control step ms | ratio to {GOAL_MS:.0f} ms (CPU) | step vs "
        f"{threads[0]} thread(s) (wall) | localise ms | sample ms | MPPI ms | train samples/s |"
    )
    print("|" + "---|" * 10)
    for key in chosen:
        name, cfg = configs[key]
        first = None
        for n in threads:
            torch.set_num_threads(n)
            c = time_control(cfg, args.ticks, args.radius, args.samples)
            batch = args.batch if cfg != NomadConfig() else max(2, args.batch // 2)
            sps = time_training(cfg, args.train_steps, batch)
            first = first or c["step"][0]

            def cell(k: str, c: dict[str, tuple[float, float]] = c) -> str:
                return f"{c[k][0]:.1f} / {c[k][1]:.1f}"

            print(
                f"| {name} | {n} | {count_parameters(build_model_seeded(cfg, 0)) / 1e6:.2f} | {cell('step')} | "
                f"{c['step'][1] / GOAL_MS:.2f} | {c['step'][0] / first:.2f} | {cell('localise')} | "
                f"{cell('sample')} | {cell('mppi')} | {sps[0]:.1f} / {sps[1]:.1f} |",
                flush=True,
            )
    lanes = [int(n) for n in args.lanes.split(",") if n.strip()]
    if lanes:
        torch.set_num_threads(threads[0])
        print(f"\nWaypoint sampling of several episodes in one batch (rollout.lanes), {threads[0]} thread(s): "
              f"ms per lane and tick, wall / CPU-per-thread")
        print("| config | " + " | ".join(f"{n} lanes" for n in lanes) + " | " +
              " | ".join(f"{n} vs {lanes[0]} (wall)" for n in lanes[1:]) + " |")
        print("|" + "---|" * (2 * len(lanes)))
        for key in chosen:
            name, cfg = configs[key]
            t = time_lanes(cfg, lanes, args.ticks, args.samples)
            print(f"| {name} | " + " | ".join(f"{t[n][0]:.1f} / {t[n][1]:.1f}" for n in lanes) + " | " +
                  " | ".join(f"{t[lanes[0]][0] / t[n][0]:.2f}x" for n in lanes[1:]) + " |", flush=True)


if __name__ == "__main__":
    main()
