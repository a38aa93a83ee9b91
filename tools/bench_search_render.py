"""Benchmark the pose search's renders of a trained splat with faint Gaussians left out (localize.render_opacity_min).

Usage::

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python tools/bench_search_render.py SPLAT.mcap [--opacity-min 0 0.02 0.05]
        [--batches 10] [--batch 8] [--scale 1.0]

For each cut, the splat without its Gaussians of opacity below it is rendered as the fine search renders it
(:class:`pipeline.nav.splatcam.SplatCamera` at the splat's training resolution times ``--scale``, batches of
``--batch`` poses drawn from the DB's camera poses with a random offset). The cuts are interleaved batch by batch,
so that machine load affects all alike. Prints per cut: Gaussians kept, median ms per batch, the speed-up over the
first cut, and the PSNR of its renders against the first cut's (what leaving the Gaussians out changes). A cut
only speeds the search up; whether the estimates stay right is for ``pipeline run localize`` on val scenes.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np
import torch

from pipeline.artefacts.splat import TOPICS, load_splat, splat_camera, splat_cameras
from pipeline.geometry import matrix_to_pose2d
from pipeline.io.mcap_io import McapReader
from pipeline.splat.model import prune_opacity


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR (dB) of a batch of uint8 renders ``a`` (B, H, W, 3) against ``b`` over all their pixels at once
    (:func:`pipeline.splat.metrics.psnr` at peak 255, the batch stacked into one image); inf when identical."""
    from pipeline.splat.metrics import psnr as psnr_t

    def stacked(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(x.reshape(-1, *x.shape[-2:])).double()

    return float(psnr_t(stacked(a), stacked(b), max_val=255.0))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("splat", type=Path, help="a splat artefact (splat.mcap with its PLY sidecar)")
    ap.add_argument("--opacity-min", type=float, nargs="+", default=[0.0, 0.02, 0.05])
    ap.add_argument("--batches", type=int, default=10)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--scale", type=float, default=1.0, help="render scale (localize.render_scale)")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    try:
        with McapReader(args.splat, TOPICS) as r:
            model = load_splat(r)
            cam = splat_camera(r, args.backend, args.scale)
            _, T_db = splat_cameras(r)
    except Exception as e:  # noqa: BLE001  (one line naming the file)
        print(f"error: {args.splat}: {e}", file=sys.stderr)
        return 2
    cuts = [(om, prune_opacity(model, om)[0].activated()) for om in args.opacity_min]
    db = np.array([matrix_to_pose2d(T) for T in T_db])
    rng = np.random.default_rng(args.seed)
    times: dict[float, list[float]] = {om: [] for om, _ in cuts}
    quality: dict[float, list[float]] = {om: [] for om, _ in cuts}
    cam.render(cuts[0][1], db[:1], args.batch)  # compile the kernels before timing
    for _ in range(args.batches):
        poses = db[rng.integers(0, len(db), args.batch)] + rng.normal(0.0, [0.3, 0.3, 0.3], (args.batch, 3))
        ref = None
        for om, act in cuts:
            t0 = time.perf_counter()
            rgb = cam.render(act, poses, args.batch)
            times[om].append(time.perf_counter() - t0)
            ref = rgb if ref is None else ref
            quality[om].append(psnr(rgb, ref))
    base = statistics.median(times[cuts[0][0]])
    print(f"{args.splat}: {model.num_gaussians} Gaussians, {cam.width}x{cam.height}, "
          f"{args.batches} batches of {args.batch}")
    print("| opacity min | Gaussians kept | ms / batch | speed-up | PSNR vs first cut dB (min) |")
    print("|---|---|---|---|---|")
    for om, act in cuts:
        med = statistics.median(times[om])
        q = min(quality[om])
        print(f"| {om:g} | {len(act['means'])} | {1000 * med:.0f} | {base / med:.2f}x | "
              f"{'identical' if q == float('inf') else f'{q:.1f}'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
