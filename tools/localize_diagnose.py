"""Why did a start/goal pose search fail: the search, or the map?

For every query of a cached ``localize`` artefact, renders the splat at the estimate and at the true pose
(mapped into the splat frame through the evaluation-only Sim(3) to ground truth) and scores both against the
query image with the stage's perceptual loss. A failed query whose true pose scores *better* than its estimate is
a **search** failure (more trials or another seeding would help); one whose true pose scores worse is a **map**
failure (the splat does not render that view well enough; more DB images or training would help).

Usage::

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python tools/localize_diagnose.py --cache DIR [-p env=small -p db_size=300
        -p trials=10 ...]

Prints one Markdown table (one row per query) and the counts of each verdict. The parameters must name the
cached ``localize`` target exactly as it was run (the stage is not re-run; a missing target is an error).

``--sweep`` says, for each query, where the search's candidates stood against the truth: the rank of the truth's
basin among the coarse lattice's distinct basins (the sweep hands the first ``search.grid_keep`` of them to the
fine search; ``outside (d m)`` when the truth lies d m outside the search's bounds, ``dropped`` when the lattice
cells near it were dropped as colliding), whether one of the retrieval seeds lies in it, and whether the truth
itself collides in the map (its loss in the search then carries the collision penalty, which the losses in this
table leave out). It builds the coarse lattice once (as the stage does) and re-scores it per query; a search
failure whose truth basin ranks past ``grid_keep`` and holds no seed was never offered to the fine search.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from pipeline.nav.searcher import PoseSearcher


def main(argv: list[str] | None = None) -> int:
    """Run the diagnosis; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("-p", dest="params", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--images", default="", metavar="DIR",
                    help="also write DIR/<episode>-<role>.png per query: the query, the render at the truth and the "
                         "render at the estimate, side by side")
    ap.add_argument("--sweep", action="store_true",
                    help="also give the rank of the truth's basin in the coarse sweep and whether a retrieval seed "
                         "lies in it (builds the coarse lattice: minutes on a large map)")
    args = ap.parse_args(argv)


    from PIL import Image

    from pipeline.artefacts import episodes as episodes_art
    from pipeline.artefacts.explore import read_explore
    from pipeline.artefacts.sfm import world_from_splat
    from pipeline.artefacts.splat import load_splat, pose_searcher, splat_camera
    from pipeline.config import parse_assignments
    from pipeline.core.cache import Cache
    from pipeline.core.graph import resolve
    from pipeline.core.runner import Runner
    from pipeline.core.stage import load_stages
    from pipeline.errors import PipelineError
    from pipeline.geometry import matrix_to_pose2d, to_metric
    from pipeline.io.images import resize_rgb
    from pipeline.io.mcap_io import McapReader
    from pipeline.io.schemas import pb
    from pipeline.nav.perceptual import EfficientNetPerceptual
    from pipeline.stages.localize import LocalizeConfig

    try:
        load_stages()
        params = parse_assignments(args.params)
        root = resolve("localize", params)
        cache = Cache(args.cache)
        names = ("splat", "episodes", "sfm") + (("explore",) if args.sweep else ())
        nodes = {"localize": root, **{n: root.inputs[n] for n in names}}
        arts = {}
        runner = Runner(cache, None)
        for name, node in nodes.items():
            # plan each node as its own root: below a target cached by recipe the plan skips its inputs (no key)
            key = next((item.key for item in runner.plan(node) if item.node is node), None)
            art = cache.lookup(key) if key else None
            if art is None:
                raise PipelineError(f"{name} is not cached in {args.cache} for these parameters")
            arts[name] = art
    except PipelineError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    cfg = root.config
    assert isinstance(cfg, LocalizeConfig)
    searcher = None
    with McapReader(arts["splat"].mcap) as r:
        model = load_splat(r)
        act = model.activated()
        cam = splat_camera(r, cfg.backend, cfg.render_scale)
        if args.sweep:
            with McapReader(arts["explore"].mcap) as re:
                searcher = pose_searcher(r, read_explore(re), cfg, coarse=True, model=model)
    with McapReader(arts["sfm"].mcap) as r:
        world_from = world_from_splat(r)
    with McapReader(arts["episodes"].mcap) as r:
        images = {role: episodes_art.read_images(r, role) for role in episodes_art.ROLES}
    with McapReader(arts["localize"].mcap) as r:
        estimates = r.read_all("/localize/estimates", pb.PoseEstimate)

    def to_world(q: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.array(matrix_to_pose2d(to_metric(world_from, cam.rig.T_world_cam(q[None])[0])))

    # The splat-to-world map of planar poses is a planar similarity: invert it from three probes.
    p0, px, py = (to_world(np.array(v, dtype=np.float64)) for v in ([0, 0, 0], [1, 0, 0], [0, 1, 0]))
    lin = np.stack([px[:2] - p0[:2], py[:2] - p0[:2]], axis=1)

    def to_splat(x: float, y: float, yaw: float) -> NDArray[np.float64]:
        xy = np.linalg.solve(lin, np.array([x, y]) - p0[:2])
        yaw0 = to_world(np.array([xy[0], xy[1], 0.0]))[2]
        return np.array([xy[0], xy[1], yaw - yaw0])

    metric = EfficientNetPerceptual()
    counts = {"ok": 0, "search": 0, "map": 0}
    out_dir = Path(args.images) if args.images else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    sweep_cols = " truth basin rank (of distinct) | seed in it | truth collides |" if searcher is not None else ""
    print("| episode | role | PE ok | loss at estimate | loss at truth | verdict |" + sweep_cols)
    print("|---|---|---|---|---|---|" + ("---|---|---|" if searcher is not None else ""))
    ranks: dict[str, list[int]] = {"ok": [], "search": [], "map": []}  # -1 outside the bounds, 0 dropped
    for e in estimates:
        truth = to_splat(e.truth.x, e.truth.y, e.truth.yaw)
        est = np.array([e.estimate.x, e.estimate.y, e.estimate.yaw])
        target = resize_rgb(images[e.role][e.episode], cam.width, cam.height)
        renders = cam.render(act, np.stack([est, truth]))
        loss_est, loss_truth = metric.distance(target, renders)
        if out_dir is not None:
            strip = np.concatenate([target, np.asarray(renders[1]), np.asarray(renders[0])], axis=1)
            Image.fromarray(np.ascontiguousarray(strip, dtype=np.uint8)).save(out_dir / f"{e.episode}-{e.role}.png")
        verdict = "ok" if e.pe_success else ("search" if loss_truth < loss_est else "map")
        counts[verdict] += 1
        extra = ""
        if searcher is not None:
            rank, seeded, beyond = _sweep_standing(searcher, target, truth)
            ranks[verdict].append(rank)
            collides = bool(searcher.collide(truth[None])[0])
            where = {0: "dropped", -1: f"outside ({beyond:.2f} m)"}.get(rank, str(rank))
            extra = f" {where} | {'yes' if seeded else 'no'} | {'yes' if collides else 'no'} |"
        print(f"| {e.episode} | {e.role} | {'yes' if e.pe_success else 'no'} | {loss_est:.3f} | {loss_truth:.3f} | "
              f"{verdict} |" + extra)
    print(f"\n{counts['ok']} found, {counts['search']} search failures (the truth scores better), "
          f"{counts['map']} map failures (the truth scores worse than the wrong estimate)")
    if searcher is not None:
        keep = searcher.scfg.grid_keep
        for v in ("search", "map"):
            within = sum(1 for k in ranks[v] if 0 < k <= keep)
            print(f"{v} failures: truth basin within the sweep's {keep} kept basins for {within} of {len(ranks[v])}; "
                  f"{ranks[v].count(-1)} outside the bounds, {ranks[v].count(0)} in dropped cells; ranks "
                  f"{sorted(k for k in ranks[v] if k > 0)}")
    return 0


def _sweep_standing(s: PoseSearcher, target: NDArray[np.uint8],
                    truth: NDArray[np.float64]) -> tuple[int, bool, float]:
    """(rank of the truth's basin among the coarse lattice's distinct basins, 1-based: 0 when no lattice pose
    lies in it, -1 when the truth is outside the search's bounds; whether a retrieval seed lies in it; how far
    the truth lies outside the bounds, m, 0 inside), with the basins as the coarse sweep picks them."""
    from pipeline.nav.posesearch import _distinct_starts, _wrap, retrieve, search_bounds, sweep_basin

    cfg = s.scfg
    radius, yaw_tol = sweep_basin(cfg)

    def near(q: NDArray[np.float64]) -> NDArray[np.bool_]:
        q = np.atleast_2d(q)
        return (np.hypot(q[:, 0] - truth[0], q[:, 1] - truth[1]) <= radius) & (
            np.abs(np.asarray(_wrap(q[:, 2] - truth[2]))) <= yaw_tol)

    bank = s.bank
    losses = s.coarse_metric.distance_to_features(target, bank.features)
    starts = _distinct_starts(bank.poses, losses, len(bank.poses), radius, yaw_tol)
    hit = near(bank.poses[starts])
    lo, hi = search_bounds(s.db_poses, cfg)
    beyond = float(np.hypot(*np.maximum(np.maximum(lo - truth[:2], truth[:2] - hi), 0.0)))
    rank = int(np.argmax(hit)) + 1 if hit.any() else (0 if beyond == 0.0 else -1)
    seeds = retrieve(s.desc_model.descriptor(target)[0], s.db_desc, cfg.n_seeds)
    return rank, bool(near(s.db_poses[seeds]).any()), beyond


if __name__ == "__main__":
    sys.exit(main())
