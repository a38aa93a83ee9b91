"""Per-query localisation rows of every cached map (queries.csv) and the paired comparisons of this README.

    .venv/bin/python datasets/results/capacity-2026-12-24/queries.py --cache DIR > queries.csv
    .venv/bin/python datasets/results/capacity-2026-12-24/queries.py --compare queries.csv
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from pathlib import Path

import pipeline.core.isa  # noqa: F401


def dump(cache_dir: Path) -> None:
    from pipeline.artefacts.splat import read_info
    from pipeline.core.cache import Cache
    from pipeline.io.schemas import pb

    sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "tools"))
    from map_cells import _upstream as up  # the same walk up the inputs as the maps table

    arts = {a.key: a for a in Cache(cache_dir).iter_artefacts() if a.stage != "?"}
    ms = {k: dict(a.manifest) for k, a in arts.items()}

    w = csv.writer(sys.stdout)
    w.writerow(["env", "db_size", "gaussians", "psnr", "episode", "role", "pe_success", "confidence", "ambiguous",
                "position_error_m", "yaw_error_deg"])
    for k, a in sorted(arts.items()):
        if a.stage != "localize":
            continue
        sp, ex, sc = up(ms, k, "splat"), up(ms, k, "explore"), up(ms, k, "scene")
        with arts[sp].open() as r:
            info = read_info(r)
        env = ms[sc]["components"]["config"]["env"]
        db = ms[ex]["components"]["config"]["db_size"]
        with a.open() as r:
            for e in r.read_all("/localize/estimates", pb.PoseEstimate):
                w.writerow([env, db, info.num_gaussians, f"{info.heldout_psnr:.2f}", e.episode, e.role,
                            int(e.pe_success), f"{e.confidence:.3f}", int(e.ambiguous), f"{e.position_error_m:.3f}",
                            f"{e.yaw_error_deg:.1f}"])


def compare(path: Path) -> None:
    from scipy.stats import binomtest

    from pipeline.report import mcnemar_p

    rows = list(csv.DictReader(path.open()))
    cells: dict[tuple[str, str], dict[int, dict[tuple[int, str], dict[str, str]]]] = defaultdict(dict)
    for r in rows:
        cells[(r["env"], r["db_size"])].setdefault(int(r["gaussians"]), {})[(int(r["episode"]), r["role"])] = r
    for (env, db), maps in sorted(cells.items()):
        print(f"## {env}/{db}")
        eps: dict[int, dict[int, bool]] = {}
        for g, q in sorted(maps.items()):
            both: dict[int, bool] = {}
            for (ep, _), r in q.items():
                both[ep] = both.get(ep, True) and r["pe_success"] == "1"
            eps[g] = both
            k, n = sum(both.values()), len(both)
            ci = binomtest(k, n).proportion_ci(method="wilson")
            found = sum(r["pe_success"] == "1" for r in q.values())
            amb = [r for r in q.values() if r["ambiguous"] == "1"]
            sure = [r for r in q.values() if r["ambiguous"] == "0"]
            print(f"{g} Gaussians (PSNR {next(iter(q.values()))['psnr']}): queries {found}/{len(q)}, "
                  f"PE-SR {k}/{n} = {k / n:.2f} (Wilson {ci.low:.2f}-{ci.high:.2f}); "
                  f"confidence >= threshold: {sum(r['pe_success'] == '1' for r in sure)}/{len(sure)} right, "
                  f"below: {sum(r['pe_success'] == '0' for r in amb)}/{len(amb)} wrong")
        if len(eps) == 2:
            (ga, a), (gb, b) = sorted(eps.items())
            only_a = sum(a[e] and not b[e] for e in a)
            only_b = sum(b[e] and not a[e] for e in a)
            p = mcnemar_p(only_a, only_b)
            qa, qb = maps[ga], maps[gb]
            qa_only = sum(qa[x]["pe_success"] == "1" and qb[x]["pe_success"] == "0" for x in qa)
            qb_only = sum(qb[x]["pe_success"] == "1" and qa[x]["pe_success"] == "0" for x in qa)
            pq = mcnemar_p(qa_only, qb_only)
            print(f"paired episodes (PE both): only {ga} {only_a}, only {gb} {only_b}, exact McNemar p = {p:.3f}; "
                  f"queries: only {ga} {qa_only}, only {gb} {qb_only}, p = {pq:.3f} (start and goal of an episode "
                  "are not independent)")
        print()


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache", type=Path)
    ap.add_argument("--compare", type=Path)
    a = ap.parse_args()
    if a.cache:
        dump(a.cache)
    if a.compare:
        compare(a.compare)
