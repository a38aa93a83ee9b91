"""Pair the localisations of each cached map query by query: the default search against ``search.bounds_margin``.

Usage::

    .venv/bin/python datasets/results/search-bounds-2026-12-25/pair.py CACHE [CACHE ...]

Per map: queries found (``pe_success``) and PE-SR of each arm, the queries only one arm found, the exact McNemar
p (two-sided binomial on the discordant pairs), the per-query search time and the coarse lattice's build time
from the manifests' timings; then the totals. Reads artefacts only.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "tools"))

import map_cells  # noqa: E402  (tools/ is not a package)

from pipeline.report import mcnemar_p  # noqa: E402


def main(caches: list[str]) -> int:
    from pipeline.config import flatten
    from pipeline.core.cache import Cache
    from pipeline.io.schemas import pb

    print("| cell | arm | found | PE-SR | only this arm | McNemar p | s / query | lattice s |")
    print("|---|---|---|---|---|---|---|---|")
    tot = {"default": [0, 0, 0], "wide": [0, 0, 0]}  # found, both-found episodes, only-this-arm
    for c in caches:
        cache = Cache(Path(c))
        arts = {a.key: a for a in cache.iter_artefacts() if a.stage != "?"}
        ms = {k: dict(a.manifest) for k, a in arts.items()}
        for sk, sm in ms.items():
            if sm["stage"] != "splat":
                continue
            sc = map_cells._upstream(ms, sk, "scene")
            ex = map_cells._upstream(ms, sk, "explore")
            env = ms[sc]["components"]["config"]["env"] if sc else "?"
            cell = f"{env}/{ms[ex]['components']['config']['db_size']}" if ex else env
            arms = {}
            for lk, lm in ms.items():
                if lm["stage"] != "localize" or sk not in map_cells._inputs(lm):
                    continue
                # the arm by its box alone (the other settings are the stage's defaults in both)
                margin = flatten(lm["components"]["config"]).get("search.bounds_margin")
                name = {0.5: "default", 1.5: "wide"}.get(margin)
                if name:
                    with arts[lk].open() as r:
                        est = {(e.episode, e.role): e for e in r.read_all("/localize/estimates", pb.PoseEstimate)}
                    arms[name] = (est, lm["timings"].get("stage", {}))
            if set(arms) != {"default", "wide"}:
                continue
            d, w = arms["default"][0], arms["wide"][0]
            assert d.keys() == w.keys(), cell
            only = {"default": sum(d[q].pe_success and not w[q].pe_success for q in d),
                    "wide": sum(w[q].pe_success and not d[q].pe_success for q in d)}
            p = mcnemar_p(only["default"], only["wide"])
            for name in ("default", "wide"):
                est, tm = arms[name]
                eps = sorted({q[0] for q in est})
                both = sum(est[(e, "start")].pe_success and est[(e, "goal")].pe_success for e in eps)
                found = sum(e.pe_success for e in est.values())
                tot[name][0] += found
                tot[name][1] += both
                tot[name][2] += only[name]
                print(f"| {cell} | {name} | {found}/{len(est)} | {both}/{len(eps)} | {only[name]} | {p:.3f} | "
                      f"{float(tm.get('search_s_per_query', 0)):.1f} | {float(tm.get('coarse_bank_s', 0)):.0f} |")
    p = mcnemar_p(tot["default"][2], tot["wide"][2])
    for name, (found, both, only) in tot.items():
        print(f"| **all** | {name} | {found} | {both} | {only} | {p:.3f} | | |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
