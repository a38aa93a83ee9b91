"""Tracking benchmark: NoMaD following target sequences on validation scenes, one or more checkpoints compared.

Usage::

    python tools/bench_tracking.py --cache DIR [--checkpoint A.pt --checkpoint B.pt ...] [--scenes 8]
        [--trials 5] [--envs small,medium,large] [-p key=value ...] [--md out.md] [--csv out.csv]

Runs the ``tracking`` target (``pipeline run tracking``: oracle rollouts on ``val-<k>`` at the paper's
protocol, 500 steps) once per checkpoint, on the same episodes, and prints one table: SR with its Wilson 95 %
interval, SPL, how episodes ended (reached / stopped early = false arrival / max_steps), the share of steps
whose closest node is within one node of the true nearest target, and the median distance of the robot to
the target path. Each checkpoint after the first is compared with the first episode by episode (exact
McNemar test on the discordant pairs): a difference with p >= 0.05 is noise at this sample size.
Test envs (``--envs small,medium,large``) are for reporting a shipped checkpoint, never for tuning.

``--compare BASE.csv OTHER.csv ...`` runs nothing: it pairs ``episodes.csv`` files that tracking runs wrote
(their sidecars, e.g. under ``datasets/results/``) by (env, episode) and prints each file's SR against the
first one's with the same exact McNemar test. A run given as comma-joined files (``b0.csv,b1.csv,b2.csv``, one per
rollout seed) pools them: its k-th file pairs with the k-th file of every other run.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def mcnemar_exact(a: list[bool], b: list[bool]) -> tuple[int, int, float]:
    """(a only, b only, two-sided exact p) over paired outcomes."""
    from pipeline.report import mcnemar_p

    only_a = sum(x and not y for x, y in zip(a, b, strict=True))
    only_b = sum(y and not x for x, y in zip(a, b, strict=True))
    return only_a, only_b, mcnemar_p(only_a, only_b)


def compare_csv(paths: list[Path]) -> int:
    """Paired comparison of tracking ``episodes.csv`` files against the first; returns the exit code.

    A path holding commas is a pooled run: its k-th file's episodes pair with the k-th file of the others.
    """
    from pipeline.report import wilson_interval

    runs = []
    groups = [[Path(q) for q in str(p).split(",")] for p in paths]
    if len({len(g) for g in groups}) != 1:
        print(f"bench_tracking: --compare: every run needs as many files (seeds), got {[len(g) for g in groups]}",
              file=sys.stderr)
        return 2
    for group in groups:
        run: dict[tuple[int, str, str], bool] = {}
        for k, p in enumerate(group):
            try:
                with p.open(newline="") as f:
                    run.update({(k, r["env"], r["episode"]): r["success"] == "True" for r in csv.DictReader(f)})
            except (OSError, KeyError) as e:
                print(f"bench_tracking: {p}: not a tracking episodes.csv ({e})", file=sys.stderr)
                return 2
        runs.append(run)
    base = runs[0]
    print(f"{'file':>40} | episodes | SR | 95 % CI | only base / only this | McNemar p")
    for group, run in zip(groups, runs, strict=True):
        keys = sorted(set(base) & set(run))
        x = sum(run[k] for k in keys)
        lo, hi = wilson_interval(x, len(keys))
        name = group[0].name + (f" (+{len(group) - 1} pooled)" if len(group) > 1 else "")
        head = f"{name:>40} | {len(keys):8d} | {x / max(1, len(keys)):.2f} | {lo:.2f}-{hi:.2f}"
        if run is base:
            print(f"{head} | (base)")
            continue
        a, b, pv = mcnemar_exact([base[k] for k in keys], [run[k] for k in keys])
        print(f"{head} | {a} / {b} | {pv:.3g}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", type=Path, default=None, help="the cache (required unless --compare)")
    ap.add_argument("--compare", type=Path, nargs="+", default=None, metavar="EPISODES_CSV",
                    help="compare tracking episodes.csv files (the first is the base; a,b,c pools seeds); runs nothing")
    ap.add_argument("--checkpoint", action="append", default=[], help="vnm.checkpoint value (default: shipped)")
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--first-scene", type=int, default=0)
    ap.add_argument("--family", default="val", help="validation family: val, or val-<variant> (e.g. val-wide)")
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--max-steps", type=int, default=500)
    ap.add_argument("--envs", default="", help="comma-separated envs instead of the val scenes (reporting only)")
    ap.add_argument("--executor", default="process", choices=("local", "process"))
    ap.add_argument("-j", "--jobs", type=int, default=2)
    ap.add_argument("-p", "--param", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--md", type=Path, default=None)
    ap.add_argument("--csv", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.compare:
        return compare_csv(args.compare)
    if args.cache is None:
        ap.error("--cache is required (or --compare)")

    from pipeline.artefacts.tracking import TOPICS as TRACKING_TOPICS
    from pipeline.config import parse_assignments
    from pipeline.core.cache import Cache
    from pipeline.core.executors import make_executor
    from pipeline.core.graph import resolve
    from pipeline.core.runner import Runner
    from pipeline.core.stage import load_stages
    from pipeline.io.mcap_io import McapReader
    from pipeline.io.schemas import pb
    from pipeline.stages.vnm import DEFAULT_CHECKPOINT

    load_stages()
    base = {"tracking.scenes": str(args.scenes), "tracking.first_scene": str(args.first_scene),
            "tracking.family": args.family,
            "trials": str(args.trials), "tracking.max_steps": str(args.max_steps), **parse_assignments(args.param)}
    if args.envs:
        base["tracking.envs"] = args.envs
    ckpts = args.checkpoint or [DEFAULT_CHECKPOINT]
    cache = Cache(args.cache)
    results = []
    for ck in ckpts:
        root = resolve("tracking", {**base, "vnm.checkpoint": ck})
        ex = make_executor(args.executor, jobs=args.jobs)
        try:
            report = Runner(cache, ex).run(root)
        finally:
            ex.shutdown()
        if report.failures:
            for _n, err, _c in report.failures:
                print(f"error: {err}", file=sys.stderr)
            return 1
        art = report.artefacts[id(root)]
        with McapReader(art.mcap, TRACKING_TOPICS) as r:
            rows = list(csv.DictReader(r.sidecar("episodes.csv").open(encoding="utf-8")))
            summary = r.first("/tracking/summary", pb.Scalars).values
        results.append((ck, rows, dict(summary)))

    head = ("| checkpoint | n | SR | 95 % CI | SPL | reached | stopped early | max_steps | node +-1 | median path m "
            "| vs first: only first / only this / McNemar p |")
    lines = [head, "|" + "---|" * 11]
    first = [row["success"] == "True" for row in results[0][1]]
    for i, (ck, rows, s) in enumerate(results):
        ok = [row["success"] == "True" for row in rows]
        cmp = "-"
        if i:
            a, b, p = mcnemar_exact(first, ok)
            cmp = f"{a} / {b} / {p:.3g}"
        lines.append(f"| {Path(ck).name} | {int(s['episodes'])} | {s['sr']:.2f} | {s['sr_low']:.2f}-{s['sr_high']:.2f} "
                     f"| {s['spl']:.2f} | {int(s['reached'])} | {int(s['stopped_early'])} | {int(s['max_steps'])} "
                     f"| {s['node_within_one']:.2f} | {s['median_path_distance_m']:.2f} | {cmp} |")
    where = args.envs or f"{args.family}-{args.first_scene}..{args.family}-{args.first_scene + args.scenes - 1}"
    text = (f"Tracking benchmark: {where}, {args.trials} episodes each, max {args.max_steps} steps, oracle targets\n\n"
            + "\n".join(lines) + "\n")
    print(text)
    if args.md:
        args.md.write_text(text, encoding="utf-8")
    if args.csv:
        with args.csv.open("w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["checkpoint", *results[0][1][0].keys()])
            for ck, rows, _ in results:
                for row in rows:
                    w.writerow([Path(ck).name, *row.values()])
    return 0


if __name__ == "__main__":
    sys.exit(main())
