"""How far splat renders are from the simulator's views, next to the training-time degradation.

Usage::

    python tools/render_gap.py --cache DIR -p env=small -p db_size=300 [-p splat.train.iterations=1500 ...]

Reads (or builds) the ``targets`` of ``method=oracle`` (simulator renders along the true shortest path) and
``method=splat-oracle`` (the splat's renders at the same poses) and prints the PSNR and a blur measure (mean
gradient magnitude, relative to the simulator's) of the splat renders, and the same for the simulator views
passed through :func:`pipeline.vnm.images.degrade_like_splat` (``vnm.train.degraded_prob``'s goal images), so that the
degradation can be compared with what a splat really renders. On a test env this is a measurement to report,
not a setting to tune.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR (dB) of one uint8 image against another (:func:`pipeline.splat.metrics.psnr` at peak 255)."""
    import torch

    from pipeline.splat.metrics import psnr as psnr_t

    return float(psnr_t(torch.from_numpy(a).double(), torch.from_numpy(b).double(), max_val=255.0))


def sharpness(a: np.ndarray) -> float:
    g = a.astype(np.float64).mean(axis=-1)
    return float(np.mean(np.abs(np.diff(g, axis=0))) + np.mean(np.abs(np.diff(g, axis=1))))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("-p", "--param", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)

    from pipeline.artefacts.targets import read_targets
    from pipeline.config import parse_assignments
    from pipeline.core.cache import Cache
    from pipeline.core.executors import make_executor
    from pipeline.core.graph import resolve
    from pipeline.core.runner import Runner
    from pipeline.core.stage import load_stages
    from pipeline.io.mcap_io import McapReader
    from pipeline.vnm.images import degrade_like_splat

    load_stages()
    params = parse_assignments(args.param)
    seqs = {}
    for method in ("oracle", "splat-oracle"):
        root = resolve("targets", {**params, "method": method})
        ex = make_executor("local")
        try:
            report = Runner(Cache(args.cache), ex).run(root)
        finally:
            ex.shutdown()
        if report.failures:
            print(f"error: {report.failures[0][1]}", file=sys.stderr)
            return 1
        with McapReader(report.artefacts[id(root)].mcap) as r:
            seqs[method] = read_targets(r)
    sim, spl = [], []
    for e, o in seqs["oracle"].items():
        s = seqs["splat-oracle"][e]
        n = len(o.poses)  # the last image of both is the goal image itself
        sim += list(o.images[:n])
        spl += list(s.images[:n])
    sim_a, spl_a = np.stack(sim), np.stack(spl)
    deg = degrade_like_splat(sim_a, np.random.default_rng(0))
    base = np.mean([sharpness(x) for x in sim_a])
    rows = [("splat render", spl_a), ("degrade_like_splat(simulator)", deg)]
    print(f"{len(sim_a)} views; simulator sharpness {base:.2f}")
    print("| images | PSNR vs simulator (median, p10-p90) | sharpness vs simulator |")
    print("|---|---|---|")
    for name, arr in rows:
        p = np.array([psnr(a, b) for a, b in zip(arr, sim_a, strict=True)])
        sh = np.mean([sharpness(x) for x in arr]) / base
        print(f"| {name} | {np.median(p):.1f} dB ({np.quantile(p, 0.1):.1f}-{np.quantile(p, 0.9):.1f}) | {sh:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
