"""Benchmark the pose search's perceptual distance (EfficientNet-Lite0) in its two memory layouts.

Usage::

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python tools/bench_perceptual.py [--sizes 128x224 32x64] [--batch 8]
        [--batches 12] [--image 160x90] [--threads 1]

For each working size (the fine search's 128x224 and the coarse sweep's 32x64 by default), the NCHW and the
channels-last network score ``--batches`` batches of ``--batch`` random smooth images against one target, as the
fine search scores its renders: the same target every batch. The layouts are interleaved batch by batch, so that
machine load affects both alike. Prints per (size, layout): median ms per batch, the speed-up over NCHW, and the
largest distance difference against NCHW (float rounding: 0 or ~1e-7).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.nav.perceptual import EfficientNetPerceptual, PerceptualConfig


def _size(text: str) -> tuple[int, int]:
    """'HxW' -> (H, W)."""
    h, w = (int(v) for v in text.lower().split("x"))
    return h, w


def smooth_images(n: int, height: int, width: int, seed: int) -> np.ndarray:
    """(n, height, width, 3) uint8 images: coarse random colour fields upsampled (render-like, not white noise)."""
    g = torch.from_numpy(np.random.default_rng(seed).uniform(0, 255, (n, 3, 9, 16)).astype(np.float32))
    up = F.interpolate(g, size=(height, width), mode="bilinear", align_corners=False)
    return up.clamp(0, 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=_size, nargs="+", default=[(128, 224), (32, 64)],
                    help="working sizes HxW (localize: 128x224 fine, coarse_height x coarse_width coarse)")
    ap.add_argument("--batch", type=int, default=8, help="images per batch (localize.search.batch_size)")
    ap.add_argument("--batches", type=int, default=12)
    ap.add_argument("--image", type=lambda t: _size(t)[::-1], default=(90, 160), metavar="WxH",
                    help="render size WxH (the splat's training resolution)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.batch < 1 or args.batches < 2:
        print("bench_perceptual: --batch must be >= 1 and --batches >= 2", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    h, w = args.image
    imgs = smooth_images(args.batch * args.batches + 1, h, w, args.seed)
    target, batches = imgs[0], imgs[1:].reshape(args.batches, args.batch, h, w, 3)
    print(f"{args.batches} batches of {args.batch} images {w}x{h}, {args.threads} torch thread(s)")
    print("| size | layout | ms per batch | speed-up | max abs distance diff |")
    print("|---|---|---|---|---|")
    for size in args.sizes:
        metrics = {name: EfficientNetPerceptual(PerceptualConfig(size=size, batch_size=args.batch, channels_last=cl))
                   for name, cl in (("nchw", False), ("channels_last", True))}
        times: dict[str, list[float]] = {k: [] for k in metrics}
        dists: dict[str, list[np.ndarray]] = {k: [] for k in metrics}
        for m in metrics.values():  # warm-up (oneDNN primitive creation)
            m.distance(target, batches[0])
        for b in batches:
            for name, m in metrics.items():
                t0 = time.perf_counter()
                d = m.distance(target, b)
                times[name].append(time.perf_counter() - t0)
                dists[name].append(d)
        ref_t, ref_d = statistics.median(times["nchw"]), np.concatenate(dists["nchw"])
        for name in metrics:
            t = statistics.median(times[name])
            diff = float(np.max(np.abs(np.concatenate(dists[name]) - ref_d)))
            print(f"| {size[0]}x{size[1]} | {name} | {1e3 * t:.1f} | {ref_t / t:.2f} | {diff:.1e} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
