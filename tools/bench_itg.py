"""Benchmark of ITG construction: all candidate pairs vs k-NN candidates, on CPU threads.

Usage::

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python tools/bench_itg.py [--sizes 100 300] [--threads 2] [--knn 16]
        [--window 2] [--batch 64] [--model small|full|lite]

Prints one table: per DB size N and pairing, the ordered pairs sent through the NoMaD distance head, the
wall-clock and CPU/threads build time, ms per pair, the edge count, the time of one start/goal node selection
(``locate`` over all N nodes), and the all-pairs / k-NN time ratio. The model is the small configuration (64x64;
``--model full`` for the published 96x96 one, ``--model lite`` for the frozen-trunk one of the shipped
checkpoint) with random weights (speed does not depend on them); the DB is synthetic smooth-noise images at
120x160.
"""

from __future__ import annotations

import argparse
import time

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np
import torch
from numpy.typing import NDArray

from pipeline.baselines import ItgConfig, build_itg, locate
from pipeline.vnm.model import NomadConfig, build_model_seeded


def synthetic_db(n: int, seed: int, h: int = 120, w: int = 160) -> NDArray[np.uint8]:
    """n smooth random RGB images (bilinear-upsampled 6x8 noise)."""
    rng = np.random.default_rng(seed)
    coarse = torch.from_numpy(rng.uniform(0, 255, (n, 3, 6, 8)))
    img = torch.nn.functional.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False)
    return img.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous().numpy()


def main() -> None:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 300])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--knn", type=int, default=16)
    ap.add_argument("--window", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--model", choices=("small", "full", "lite"), default="small",
                    help="small (64x64), full (published 96x96) or lite (frozen Lite0 trunk, the shipped checkpoint's)")
    ap.add_argument("--full", action="store_true", help="same as --model full")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    name = "full" if args.full else args.model
    mcfg = {"small": NomadConfig.small, "full": NomadConfig, "lite": NomadConfig.lite}[name]()
    model = build_model_seeded(mcfg, 0).eval()
    print(f"model: {name} {mcfg.image_size}, threads {args.threads}, "
          f"batch {args.batch}, knn {args.knn}, temporal window {args.window}")
    cols = (("N", 5), ("pairing", 8), ("pairs", 7), ("wall s", 8), ("cpu s", 8), ("ms/pair", 8), ("edges", 6),
            ("locate ms", 9))
    header = " ".join(f"{c:>{w}}" for c, w in cols) + f" {'ratio':>7}"
    print(header)
    print("-" * len(header))
    for n in args.sizes:
        db = synthetic_db(n, n)
        rows = {}
        for pairing in ("all", "knn"):
            cfg = ItgConfig(threshold_units=10.0, pairing=pairing, knn=args.knn, temporal_window=args.window,
                            batch_size=args.batch)
            t0, c0 = time.perf_counter(), time.process_time()
            g = build_itg(model, db, cfg)
            wall, cpu = time.perf_counter() - t0, (time.process_time() - c0) / args.threads
            t0 = time.perf_counter()
            for k in range(3):  # start and goal node selection, as the targets stage does per episode
                locate(model, g, db[(7 * k) % n], direction="to_node")
                locate(model, g, db[(5 * k) % n], direction="from_node")
            loc = (time.perf_counter() - t0) / 6
            rows[pairing] = (g.n_pairs_evaluated, wall, cpu, g.n_edges, loc)
        for pairing, (pairs, wall, cpu, edges, loc) in rows.items():
            ratio = rows["all"][1] / wall
            ms = 1e3 * wall / max(pairs, 1)
            print(f"{n:>5} {pairing:>8} {pairs:>7} {wall:>8.2f} {cpu:>8.2f} {ms:>8.3f} {edges:>6} "
                  f"{1e3 * loc:>9.0f} {ratio:>6.1f}x")
    print("ratio = all-pairs wall time / this row's wall time")


if __name__ == "__main__":
    main()
