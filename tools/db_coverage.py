"""Did the image DB ever see where the episodes start and end? Coverage of the start/goal queries by the DB.

A start or goal view whose surroundings no DB image saw cannot be localised in any map built from that DB: there
is nothing of it in the splat (``tools/localize_diagnose.py`` then reports a "map" failure, the render at the
true pose scoring worse than a wrong one). For every query of an (env, DB size, episodes) cell this builds only
the ``explore`` and ``episodes`` stages (seconds; no SfM, no splat) and reports, from the ground-truth poses, the
nearest DB camera and how many DB cameras stand within ``--radius`` metres facing within ``--yaw`` degrees of the
query's heading ("covered" when at least one does).

Usage::

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python tools/db_coverage.py --cache DIR -p env=val-wide-0 -p db_size=300 \\
        -p trials=10 [--radius 1.0 --yaw 45]

Prints one Markdown row per query, then the covered share and the DB's extent against the floor's free area.
"""

from __future__ import annotations

import argparse
import sys

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np


def main(argv: list[str] | None = None) -> int:
    """Run the check; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("-p", dest="params", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--radius", type=float, default=1.0, help="a DB camera this close (m) can cover a query")
    ap.add_argument("--yaw", type=float, default=45.0, help="... if it faces within this many degrees of it")
    args = ap.parse_args(argv)

    from pipeline.artefacts.episodes import read_episodes
    from pipeline.artefacts.explore import read_explore
    from pipeline.config import parse_assignments
    from pipeline.core.cache import Cache
    from pipeline.core.executors import make_executor
    from pipeline.core.graph import resolve
    from pipeline.core.runner import Runner
    from pipeline.core.stage import load_stages
    from pipeline.errors import PipelineError
    from pipeline.geometry import wrap_angle
    from pipeline.io.mcap_io import McapReader

    try:
        load_stages()
        params = parse_assignments(args.params)
        cache = Cache(args.cache)
        arts = {}
        for name in ("explore", "episodes"):
            root = resolve(name, params)
            ex = make_executor("local", jobs=1)
            try:
                report = Runner(cache, ex).run(root)
            finally:
                ex.shutdown()
            if report.failures:
                raise PipelineError(str(report.failures[0][1]))
            arts[name] = report.artefacts[id(root)]
        with McapReader(arts["explore"].mcap) as r:
            db = np.asarray(read_explore(r, with_images=False).pose_gt, dtype=np.float64).reshape(-1, 3)
        with McapReader(arts["episodes"].mcap) as r:
            episodes = read_episodes(r)
    except PipelineError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    print(f"| episode | role | nearest DB camera (m) | DB cameras within {args.radius:g} m and {args.yaw:g} deg | "
          "covered |")
    print("|---|---|---|---|---|")
    covered = total = 0
    for ep in episodes:
        for role, q in (("start", ep.start), ("goal", ep.goal)):
            d = np.hypot(db[:, 0] - q.x, db[:, 1] - q.y)
            dyaw = np.degrees(np.abs(wrap_angle(db[:, 2] - q.yaw)))
            n = int(np.sum((d <= args.radius) & (dyaw <= args.yaw)))
            covered += n > 0
            total += 1
            print(f"| {ep.index} | {role} | {d.min():.2f} | {n} | {'yes' if n else 'no'} |")
    steps = np.hypot(*np.diff(db[:, :2], axis=0).T)
    print(f"\n{covered} of {total} queries covered ({covered / max(total, 1):.2f}); the DB: {len(db)} images over "
          f"{steps.sum():.1f} m of driving, x {db[:, 0].min():.1f}..{db[:, 0].max():.1f} m, "
          f"y {db[:, 1].min():.1f}..{db[:, 1].max():.1f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
