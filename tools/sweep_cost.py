"""Estimate what a sweep costs from the stage timings recorded in a cache (before launching a long one).

Usage::

    python tools/sweep_cost.py --cache .pipeline [-p sweep.trials=20 ...] [--workers 2 16]

Reads every manifest in the cache, derives unit costs from the measured runs (SfM seconds by mapper and DB size,
splat seconds per training step, localisation seconds per query, target seconds per episode by method, rollout
seconds per episode by method), then prices each stage the sweep would still run (``pipeline run sweep -n``'s
list) and prints a table in worker-hours with the wall time for each worker count. Unit costs are those of the
machine and load the timings came from (two stages sharing two cores here). Stages with no measurement of their
kind are listed as unpriced. The nodes already cached are listed with the time they took when they ran, so the
last line prices the whole target: what is still to run plus what the cache holds.

A splat's cost grows with its Gaussians, and under the capacity rule (``splat.capacity.per_m2``) its budget is
known only once its SfM points are: a splat is priced at the measured seconds per step and Gaussian times its
iterations and the budget its rule gives for the mapped area of the cached splat of the same env whose DB size
is nearest (the mapped floor grows with the DB), or the ceiling ``train.cap_max`` when the env has none.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import defaultdict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pipeline.core.cache import Cache

ROOT = Path(__file__).resolve().parents[1]


def _manifests(cache: Cache) -> dict[str, dict[str, Any]]:
    """``{key: manifest}`` of the cache's published entries (an unreadable manifest is left out)."""
    return {art.key: dict(art.manifest) for art in cache.iter_artefacts() if art.stage != "?"}


def _field(ms: Mapping[str, dict[str, Any]], m: dict[str, Any], name: str) -> Any:
    """A config field of the manifest's stage, else of its inputs (depth first); ``lib.field`` for a field of a
    nested config."""
    cfg: Any = m["components"]["config"]
    *outer, leaf = name.split(".")
    for part in outer:
        cfg = cfg.get(part, {}) if isinstance(cfg, dict) else {}
    if isinstance(cfg, dict) and leaf in cfg:
        return cfg[leaf]
    for ref in m.get("inputs", {}).values():
        key = ref.get("key") if isinstance(ref, dict) else ref
        if isinstance(key, str) and key in ms:
            v = _field(ms, ms[key], name)
            if v is not None:
                return v
    return None


def splat_maps(cache: Cache, ms: Mapping[str, dict[str, Any]]) -> dict[str, tuple[str, int, int, float]]:
    """``{key: (env, db_size, gaussians, mapped area m² or nan)}`` of the cache's splat artefacts (``ms``: its
    manifests, :func:`_manifests`)."""
    from pipeline.artefacts.splat import read_info, read_metadata

    out: dict[str, tuple[str, int, int, float]] = {}
    for art in cache.iter_artefacts():
        if art.stage != "splat":
            continue
        try:
            with art.open() as r:
                n = int(read_info(r).num_gaussians)
                cap = read_metadata(r).get("capacity", {})
        except Exception:  # noqa: BLE001  (an unreadable artefact is left out of the prices, not fatal)
            continue
        m = ms[art.key]
        out[art.key] = (str(_field(ms, m, "env")), int(_field(ms, m, "db_size")), n,
                        float(cap.get("mapped_area_m2", float("nan"))))
    return out


def unit_costs(ms: Mapping[str, dict[str, Any]], gaussians: Mapping[str, int] | None = None) -> dict[str, Any]:
    """Measured unit costs: ``sfm[(mapper)] = [(db_size, s)]``, and mean seconds per step/query/episode
    (``splat step`` per training step; ``splat Gaussian-step`` per step and Gaussian, for the splats whose
    Gaussians ``gaussians`` gives by key)."""
    sfm: dict[str, list[tuple[int, float]]] = defaultdict(list)
    per: dict[str, list[float]] = defaultdict(list)
    for key, m in ms.items():
        s, stage = float(m["timings"]["seconds"]), m["stage"]
        if stage == "sfm":
            mapper = _field(ms, m, "colmap.mapper") or _field(ms, m, "mapper")  # or a manifest before #19
            sfm[mapper].append((int(_field(ms, m, "db_size")), s))
        elif stage == "splat":
            iterations = _field(ms, m, "train.iterations") or _field(ms, m, "iterations")  # or a manifest before #19
            per["splat step"].append(s / int(iterations))
            if gaussians and gaussians.get(key):
                per["splat Gaussian-step"].append(s / int(iterations) / gaussians[key])
        elif stage == "localize":
            per["localize query"].append(s / (2 * int(_field(ms, m, "trials"))))
        elif stage in ("targets", "rollout"):
            per[f"{stage} episode {_field(ms, m, 'method')}"].append(s / int(_field(ms, m, "trials")))
    return {"sfm": dict(sfm), **{k: sum(v) / len(v) for k, v in per.items()}}


def splat_budget(node: Any, maps: Mapping[str, tuple[str, int, int, float]]) -> int:
    """The Gaussian budget a splat node will train: its capacity rule over the mapped area of the cached splat of
    the same env with the nearest DB size, or its ceiling ``train.cap_max`` (rule off, or no such splat)."""
    from pipeline.splat.capacity import budget

    cfg = node.config
    env, db = str(_node_field(node, "env")), int(_node_field(node, "db_size"))
    areas = [(abs(d - db), a) for e, d, _, a in maps.values() if e == env and a == a]
    if cfg.capacity.per_m2 <= 0 or not areas:
        return int(cfg.train.cap_max)
    return budget(min(areas)[1], cfg.capacity.per_m2, cfg.capacity.min_cap, cfg.train.cap_max)


def sfm_seconds(points: list[tuple[int, float]], n: int) -> float:
    """Power-law fit ``s = a n^b`` through the measured (DB size, seconds) points (linear in n with one point)."""
    pts = sorted({(d, s) for d, s in points if d > 0 and s > 0})
    if len(pts) == 1 or len({d for d, _ in pts}) == 1:
        return pts[0][1] * n / pts[0][0]
    xs, ys = [math.log(d) for d, _ in pts], [math.log(s) for _, s in pts]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sum((x - mx) ** 2 for x in xs)
    return math.exp(my + b * (math.log(n) - mx))


def main(argv: list[str] | None = None) -> int:
    from pipeline.config import parse_assignments
    from pipeline.core.graph import resolve
    from pipeline.core.runner import Runner
    from pipeline.core.stage import load_stages
    from pipeline.errors import PipelineError

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("-p", "--param", action="append", default=[], help="KEY=VALUE, as for pipeline run")
    ap.add_argument("--target", default="sweep")
    ap.add_argument("--workers", type=int, nargs="+", default=[2, 16])
    a = ap.parse_args(argv)
    load_stages()
    try:
        root = resolve(a.target, parse_assignments(a.param))
    except (PipelineError, ValueError) as e:
        print(f"sweep_cost: {e}", file=sys.stderr)
        return 2
    cache = Cache(a.cache)
    ms = _manifests(cache)
    maps = splat_maps(cache, ms)
    units = unit_costs(ms, {k: v[2] for k, v in maps.items()})
    totals: dict[str, float] = defaultdict(float)
    counts: dict[str, int] = defaultdict(int)
    unpriced: dict[str, int] = defaultdict(int)
    items = Runner(cache, None, verbose=False).plan(root)
    cached = sum(item.action != "run" for item in items)  # cached, or not needed (what uses it is cached by recipe)
    spent = measured(items, ms)
    for item in items:
        node, cfg, stage = item.node, item.node.config, item.node.name
        if item.action != "run":
            continue
        if stage not in PRICED:
            continue  # seconds to minutes
        trials = int(_node_field(node, "trials") or 0)
        label, seconds = _label(node), None
        if stage == "sfm":
            pts = units["sfm"].get(cfg.colmap.mapper)
            if pts:
                seconds = sfm_seconds(pts, int(_node_field(node, "db_size")))
        elif stage == "splat":
            if "splat Gaussian-step" in units:
                seconds = units["splat Gaussian-step"] * cfg.train.iterations * splat_budget(node, maps)
            elif "splat step" in units:
                seconds = units["splat step"] * cfg.train.iterations
        elif stage == "localize":
            seconds = units["localize query"] * 2 * trials if "localize query" in units else None
        elif stage in ("targets", "rollout"):
            k = f"{stage} episode {_node_field(node, 'method')}"
            seconds = units[k] * trials if k in units else None
        if seconds is None:
            unpriced[label] += 1
        else:
            totals[label] += seconds
            counts[label] += 1
    print(f"{'stage':<24} {'nodes':>5} {'worker-h':>9}")
    for k in sorted(totals):
        print(f"{k:<24} {counts[k]:>5} {totals[k] / 3600:>9.2f}")
    total = sum(totals.values()) / 3600
    print(f"{'total':<24} {sum(counts.values()):>5} {total:>9.2f}")
    for w in a.workers:
        print(f"wall with {w:>2} workers (perfect packing): {total / w:.1f} h")
    for k, n in sorted(unpriced.items()):
        print(f"unpriced (no measurement of this kind): {k} x{n}")
    done = sum(spent.values()) / 3600
    print(f"already cached: {cached} nodes, {done:.2f} worker-h measured in them"
          + (f" ({', '.join(f'{k} {v / 3600:.2f}' for k, v in sorted(spent.items()))})" if spent else ""))
    print(f"the whole target: {total + done:.2f} worker-h (still to run + measured in the cache)")
    return 0


PRICED = ("sfm", "splat", "localize", "targets", "rollout")
"""The stages priced here; the others (scene, explore, episodes, plan, evaluate, vnm) take seconds to minutes."""


def measured(items: list[Any], ms: Mapping[str, dict[str, Any]]) -> dict[str, float]:
    """Seconds the cached priced nodes of a plan took when they ran (their manifests' timings), by table row.

    Args:
        items: ``Runner.plan`` items.
        ms: the cache's manifests (:func:`_manifests`).
    """
    spent: dict[str, float] = defaultdict(float)
    for item in items:
        if item.action == "cached" and item.key in ms and item.node.name in PRICED:
            spent[_label(item.node)] += float(ms[item.key]["timings"]["seconds"])
    return dict(spent)


def _label(node: Any) -> str:
    """The table row a priced node counts in: ``sfm (mapper)``, ``targets (method)``, ``rollout (method)`` or the
    stage's name."""
    if node.name == "sfm":
        return f"sfm ({node.config.colmap.mapper})"
    if node.name in ("targets", "rollout"):
        return f"{node.name} ({_node_field(node, 'method')})"
    return str(node.name)


def _node_field(node: Any, name: str) -> Any:
    cfg = node.config
    if hasattr(cfg, name):
        return getattr(cfg, name)
    for child in getattr(node, "inputs", {}).values():
        v = _node_field(child, name)
        if v is not None:
            return v
    return None


if __name__ == "__main__":
    sys.exit(main())
