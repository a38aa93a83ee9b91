"""Benchmark of ITG construction: all candidate pairs vs k-NN candidates, on CPU threads.

Usage::

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python tools/bench_itg.py [--sizes 100 300] [--threads 2] [--knn 16]
        [--window 2] [--batch 64] [--full]

Prints one table: per DB size N and pairing, the ordered pairs sent through the NoMaD distance head, the
wall-clock and CPU/threads build time, ms per pair, the edge count, and the all-pairs / k-NN time ratio.
The model is the shipped small configuration (64x64; ``--full`` for the published 96x96 one) with random
weights (speed does not depend on them); the DB is synthetic smooth-noise images at 120x160.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from numpy.typing import NDArray

from pipeline.baselines import ItgConfig, build_itg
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
    ap.add_argument("--full", action="store_true", help="published 96x96 NoMaD instead of the small config")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    mcfg = NomadConfig() if args.full else NomadConfig.small()
    model = build_model_seeded(mcfg, 0).eval()
    print(f"model: {'published' if args.full else 'small'} {mcfg.image_size}, threads {args.threads}, "
          f"batch {args.batch}, knn {args.knn}, temporal window {args.window}")
    cols = ("N", 5), ("pairing", 8), ("pairs", 7), ("wall s", 8), ("cpu s", 8), ("ms/pair", 8), ("edges", 6)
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
            rows[pairing] = (g.n_pairs_evaluated, wall, cpu, g.n_edges)
        for pairing, (pairs, wall, cpu, edges) in rows.items():
            ratio = rows["all"][1] / wall
            ms = 1e3 * wall / max(pairs, 1)
            print(f"{n:>5} {pairing:>8} {pairs:>7} {wall:>8.2f} {cpu:>8.2f} {ms:>8.3f} {edges:>6} "
                  f"{ratio:>6.1f}x")
    print("ratio = all-pairs wall time / this row's wall time")


if __name__ == "__main__":
    main()
