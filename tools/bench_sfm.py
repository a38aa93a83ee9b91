"""Benchmark of the SfM library on simulator explorations, checked against ground truth.

Prints, per DB size: render time, extraction / matching / mapping times, registered fraction, ATE (absolute
and relative to the scene extent), rotation error and the error of the odometry-derived metric scale, plus
per-image ratios. Examples::

    .venv/bin/python tools/bench_sfm.py                       # quick: 60 images on `small`
    .venv/bin/python tools/bench_sfm.py --sizes 300 1000      # the issue's sizes (minutes each)
    .venv/bin/python tools/bench_sfm.py --env tiny --sizes 40 --mapper global
    .venv/bin/python tools/bench_sfm.py --sizes 1000 --cache .pipeline   # through the `sfm` stage itself

With ``--cache DIR`` each size runs as the pipeline's own ``explore`` + ``sfm`` stages (the code, config and
gates that ``pipeline run sfm -p env=E -p db_size=N`` uses, plus any ``-p`` overrides); timings come from the
artefact manifests and the result stays cached, so a later ``pipeline run splat`` on that DB reuses it.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np

from pipeline.sfm import SfmConfig, SfmError, evaluate_poses, gravity_error_deg, run_sfm, scale_error
from pipeline.sim.explore import ExploreConfig, explore
from pipeline.sim.occupancy import OccupancyGrid
from pipeline.sim.render import CameraConfig, Renderer
from pipeline.sim.robot import RobotConfig
from pipeline.sim.scenes import build_scene, scene_extent


def _row(cells: list[str], widths: list[int]) -> str:
    return " | ".join(c.rjust(w) for c, w in zip(cells, widths, strict=True))


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="small")
    ap.add_argument("--sizes", type=int, nargs="+", default=[60])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    ap.add_argument("--pairing", default="auto")
    ap.add_argument("--mapper", default="incremental")
    ap.add_argument("--camera-model", default="PINHOLE")
    ap.add_argument("--threads", type=int, default=-1)
    ap.add_argument("--mapper-threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--worker-timeout", type=float, default=3600.0,
                    help="wall-clock limit (s) of the pycolmap worker (3000 images need more than the default)")
    ap.add_argument("--no-spin", action="store_true", help="skip the exploration's initial turn in place")
    ap.add_argument("--workdir", type=Path, default=None, help="keep the COLMAP outputs here")
    ap.add_argument("--cache", type=Path, default=None,
                    help="run the pipeline's explore + sfm stages in this cache instead of the library")
    ap.add_argument("-p", "--param", action="append", default=[], metavar="KEY=VALUE",
                    help="with --cache: extra pipeline parameters (e.g. sfm.colmap.mapper=global)")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if args.cache is not None:
        return _bench_stage(args)

    scene = build_scene(args.env)
    extent = scene_extent(scene)
    renderer = Renderer(scene, CameraConfig(width=args.width, height=args.height))
    robot = RobotConfig()
    grid = OccupancyGrid.from_scene(scene, robot.radius)
    cfg = SfmConfig(camera_model=args.camera_model, pairing=args.pairing, mapper=args.mapper,
                    num_threads=args.threads, mapper_num_threads=args.mapper_threads, seed=args.seed,
                    gate_mode="warn", worker_timeout_s=args.worker_timeout)
    print(f"env={args.env} extent={extent:.2f} m  {args.width}x{args.height}  pairing={args.pairing} "
          f"mapper={args.mapper} camera={args.camera_model} threads={args.threads}/{args.mapper_threads} "
          f"cpus={os.cpu_count()}")
    head = ["N", "pairing", "pairs", "render s", "extract s", "match s", "map s", "total s", "reg", "rej",
            "ATE mm", "ATE/ext", "rot deg", "scale err", "grav deg", "ms/img ext", "ms/pair match",
            "map/extract"]
    widths = [max(len(h), 6) for h in head]
    print(_row(head, widths))
    print("-+-".join("-" * w for w in widths))
    for n in args.sizes:
        t0 = time.perf_counter()
        frames = list(explore(scene, renderer, robot, grid,
                              ExploreConfig(db_size=n, seed=args.seed, initial_spin=not args.no_spin)))
        t_render = time.perf_counter() - t0
        names = [f"f{f.index:05d}" for f in frames]
        gt = {nm: f.T_world_cam for nm, f in zip(names, frames, strict=True)}
        odom = np.array([f.odom for f in frames])
        with tempfile.TemporaryDirectory(prefix="bench_sfm_") as tmp:
            wd = (args.workdir / f"n{n}") if args.workdir else Path(tmp)
            try:
                res = run_sfm([f.rgb for f in frames], names, renderer.K, odom, cfg, wd)
            except SfmError as e:
                cells = [str(n), "-", "-", f"{t_render:.1f}", "FAILED"] + [""] * (len(head) - 5)
                print(_row(cells, widths))
                print(f"  {type(e).__name__}: {e}")
                continue
        s = res.stats
        ev = evaluate_poses(res.model.poses, gt)
        al = res.alignment
        se = f"{scale_error(al.sim.scale, ev.sim.scale):.4f}" if al else "-"
        ge = f"{gravity_error_deg(al.gravity_sfm, ev.sim):.3f}" if al else "-"
        pairs = s.num_candidate_pairs if s.num_candidate_pairs >= 0 else s.num_verified_pairs
        print(_row([
            str(n), s.pairing, str(pairs), f"{t_render:.1f}", f"{s.t_extract_s:.1f}", f"{s.t_match_s:.1f}",
            f"{s.t_map_s:.1f}", f"{s.t_total_s:.1f}", f"{s.registered_fraction:.3f}", str(s.num_rejected),
            f"{1000 * ev.ate_rmse_m:.1f}",
            f"{ev.ate_rmse_m / extent:.5f}", f"{ev.rot_err_mean_deg:.3f}", se, ge,
            f"{1000 * s.t_extract_s / n:.0f}", f"{1000 * s.t_match_s / max(pairs, 1):.2f}",
            f"{s.t_map_s / max(s.t_extract_s, 1e-9):.2f}",
        ], widths))
        if args.camera_model != "PINHOLE":
            cam = res.model.camera
            f_true = float(renderer.K[0, 0])
            print(f"  self-calibrated {cam.model} params {[round(v, 4) for v in cam.params]}; "
                  f"focal {cam.K[0, 0]:.3f} vs true {f_true:.3f} ({cam.K[0, 0] / f_true - 1:+.4%})")
        if res.gate_failures:
            print("  gate failures: " + "; ".join(res.gate_failures))
        sys.stdout.flush()
    return 0


def _bench_stage(args: argparse.Namespace) -> int:
    """``--cache`` mode: each size through the pipeline's ``explore`` and ``sfm`` stages."""
    from pipeline.artefacts.sfm import read_sfm
    from pipeline.config import parse_assignments
    from pipeline.core.cache import Cache
    from pipeline.core.executors import make_executor
    from pipeline.core.graph import resolve, topo_order
    from pipeline.core.runner import Runner
    from pipeline.io.mcap_io import McapReader

    extent = scene_extent(build_scene(args.env))
    extra = parse_assignments(args.param)
    print(f"env={args.env} extent={extent:.2f} m  via the pipeline stages, cache {args.cache}  params {extra} "
          f"cpus={os.cpu_count()}")
    head = ["N", "pairing", "mapper", "explore s", "extract s", "match s", "map s", "sfm s", "reg", "points",
            "reproj px", "ATE mm", "ATE/ext", "rot deg", "scale err", "ms/img ext", "cached"]
    widths = [max(len(h), 6) for h in head]
    print(_row(head, widths))
    print("-+-".join("-" * w for w in widths))
    cache = Cache(args.cache)
    rc = 0
    for n in args.sizes:
        root = resolve("sfm", {"env": args.env, "db_size": n, **extra})
        executor = make_executor("local")
        try:
            report = Runner(cache, executor, skip_upstream=False).run(root)
        finally:
            executor.shutdown()
        if report.failures:
            for _name, err, _code in report.failures:
                print(f"  N={n}: {err}")
            rc = 1
            continue
        arts = {node.name: report.artefacts[id(node)] for node in topo_order(root)}
        t_ex = arts["explore"].manifest["timings"]
        t_sfm = arts["sfm"].manifest["timings"]
        with McapReader(arts["sfm"].mcap, dict(arts["sfm"].manifest.get("topics", {}))) as r:
            st = read_sfm(r).stats
        stage = t_sfm["stage"]
        print(_row([
            str(n), st.pairing, st.mapper, f"{t_ex['seconds']:.1f}", f"{stage['extract_s']:.1f}",
            f"{stage['match_s']:.1f}", f"{stage['map_s']:.1f}", f"{t_sfm['seconds']:.1f}",
            f"{st.registered_fraction:.3f}", str(st.num_points), f"{st.mean_reprojection_error_px:.2f}",
            f"{1000 * st.ate_m:.1f}", f"{st.ate_m / extent:.5f}", f"{st.rotation_error_deg:.3f}",
            f"{st.scale_error_rel:.4f}", f"{1000 * stage['extract_s'] / n:.0f}",
            "yes" if "sfm" in report.hits else "no",
        ], widths))
        sys.stdout.flush()
    return rc


if __name__ == "__main__":
    sys.exit(main())
