"""Time and count the pose search's renders of a cached splat (results of 2026-12-25, issue #17).

Usage::

    OMP_WAIT_POLICY=PASSIVE PYTHONPATH=WORKTREE .venv/bin/python render_profile.py CACHE [--counts]

CACHE holds one splat artefact. Batches of 8 poses near the DB cameras (seeded offsets) are rendered as the fine
search renders them (the splat's training resolution). Prints ms per batch spent in projection, binning and
compositing over 12 batches; run it once per code version (PYTHONPATH) to compare. With ``--counts``, the
compositing kernel's inputs of 4 batches are replayed through a counting copy of
``pipeline.splat._cpu_kernels.raster_fwd`` (the same loops and tests, counters instead of outputs), which prints
per batch the intersections, the pixels in their alpha boxes and how each of those ended.
"""

from __future__ import annotations

import glob
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numba
import numpy as np

import pipeline.splat._cpu as cpu
import pipeline.splat.rasterize as ras
from pipeline.artefacts.splat import load_splat, splat_camera, splat_cameras
from pipeline.core.threads import settle_threads
from pipeline.geometry import matrix_to_pose2d
from pipeline.io.mcap_io import McapReader
from pipeline.splat._cpu_kernels import _A_T

COUNTS = ("tile intersections", "pixels in alpha boxes", "already opaque", "outside the ellipse",
          "under the alpha threshold", "composited", "reached the transmittance floor")


@numba.njit
def _count(xy: Any, conic: Any, opac: Any, feat: Any, ext: Any, offsets: Any, ids: Any, n_cams: int, width: int,
           height: int, tile_size: int, out_f: Any, out_t: Any, out_last: Any, consts: Any, pcx: Any,
           pcy: Any) -> Any:
    half, a_max, a_thr, t_min, one = consts[0], consts[1], consts[2], consts[3], consts[4]
    tiles_x = (width + tile_size - 1) // tile_size
    n_t = tiles_x * ((height + tile_size - 1) // tile_size)
    n_per_cam = opac.shape[0]
    c = np.zeros(7, np.int64)
    for t in range(n_cams * n_t):
        tt = t % n_t
        ty = tt // tiles_x
        x0, y0 = (tt - ty * tiles_x) * tile_size, ty * tile_size
        x1, y1 = min(x0 + tile_size, width), min(y0 + tile_size, height)
        tw = x1 - x0
        npx = tw * (y1 - y0)
        T = np.ones(npx, dtype=out_f.dtype)
        done = np.zeros(npx, dtype=np.bool_)
        n_done = 0
        for k in range(offsets[t], offsets[t + 1]):
            if n_done == npx:
                break
            c[0] += 1
            g = ids[k]
            gx, gy, o = xy[g, 0], xy[g, 1], opac[g % n_per_cam]
            sig_max = math.log(max(o, 1e-30) / _A_T) + 1e-5
            px_lo = max(x0, int(math.ceil(gx - ext[g, 0] - 0.5)))
            px_hi = min(x1 - 1, int(math.floor(gx + ext[g, 0] - 0.5)))
            py_lo = max(y0, int(math.ceil(gy - ext[g, 1] - 0.5)))
            py_hi = min(y1 - 1, int(math.floor(gy + ext[g, 1] - 0.5)))
            for py in range(py_lo, py_hi + 1):
                dy = gy - pcy[py]
                for px in range(px_lo, px_hi + 1):
                    i = (py - y0) * tw + px - x0
                    c[1] += 1
                    if done[i]:
                        c[2] += 1
                        continue
                    dx = gx - pcx[px]
                    sigma = half * (conic[g, 0] * dx * dx + conic[g, 2] * dy * dy) + conic[g, 1] * dx * dy
                    if sigma < 0.0 or sigma > sig_max:
                        c[3] += 1
                        continue
                    alpha = min(a_max, o * math.exp(-sigma))
                    if alpha < a_thr:
                        c[4] += 1
                        continue
                    next_t = T[i] * (one - alpha)
                    if next_t <= t_min:
                        done[i] = True
                        n_done += 1
                        c[6] += 1
                        continue
                    c[5] += 1
                    T[i] = next_t
    return c


def main(cache: str, counts: bool) -> None:
    settle_threads()
    found = [Path(p).parent / m["artefact_name"] for p in glob.glob(f"{cache}/objects/*/*/manifest.json")
             if (m := json.load(open(p)))["stage"] == "splat"]
    if len(found) != 1:  # glob order is arbitrary: with two maps it would time whichever came first
        sys.exit(f"render_profile.py: {cache} holds {len(found)} splat artefacts, not one: "
                 + ", ".join(str(f) for f in found))
    with McapReader(found[0]) as r:
        act = load_splat(r).activated()
        cam = splat_camera(r, "cpu", 1.0)
        _, T_db = splat_cameras(r)
    poses = np.array([matrix_to_pose2d(T) for T in T_db])
    rng = np.random.default_rng(0)
    n = 4 if counts else 12
    q = poses[rng.integers(0, len(poses), 8 * n)] + rng.normal(0, [0.2, 0.2, 0.3], (8 * n, 3))
    print(f"{act['means'].shape[0]} Gaussians, {cam.width}x{cam.height}, {n} batches of 8")
    if counts:
        caps: list[list[Any]] = []
        kernel = cpu.raster_fwd
        cpu.raster_fwd = lambda *a: (caps.append([x.copy() if isinstance(x, np.ndarray) else x for x in a]),
                                     kernel(*a))[1]
        cam.render(act, q)
        total = sum(_count(*a) for a in caps)
        for name, v in zip(COUNTS, total, strict=True):
            print(f"| {name} | {v / len(caps):,.0f} |")
        return
    spent: dict[str, float] = {}
    for name in ("project_cpu", "bin_gaussians_cpu", "composite_cpu"):
        def timed(*a: Any, _f: Any = getattr(ras, name), _n: str = name, **k: Any) -> Any:
            t0 = time.perf_counter()
            out = _f(*a, **k)
            spent[_n] = spent.get(_n, 0.0) + time.perf_counter() - t0
            return out
        setattr(ras, name, timed)
    cam.render(act, q[:8])  # warm-up (numba cache load)
    spent.clear()
    t0 = time.perf_counter()
    cam.render(act, q)
    total_ms = (time.perf_counter() - t0) / n * 1e3
    print(f"ms per batch: total {total_ms:.1f}, " + ", ".join(f"{k} {v / n * 1e3:.1f}" for k, v in spent.items()))


if __name__ == "__main__":
    main(sys.argv[1], "--counts" in sys.argv[2:])
