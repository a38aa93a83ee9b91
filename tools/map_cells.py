"""The maps in a cache, one Markdown row per splat (and per localisation of it): size, quality, storage, PE.

For each cached ``splat`` artefact: its env and DB size, the floor area its SfM points map and the Gaussian
budget the capacity rule gave (``splat.capacity``), the Gaussians trained, held-out PSNR / SSIM / perceptual
distance, the PLY's bytes beside the DB images' bytes (what ``no-itg`` stores; ``itg`` adds its graph, tens of
kB), the training time and the commit it was trained at; then for each ``localize`` artefact built on it: its
settings that differ from the defaults, queries found (position and heading within the PE radius), PE-SR (start
and goal both), seconds per query and queries flagged ambiguous.

Usage::

    .venv/bin/python tools/map_cells.py --cache DIR [--env large --env val-wide-0]

Nothing is computed: it reads the artefacts and their manifests.
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path
from typing import Any

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

HEADER = ("| env | DB | mapped m² | budget | Gaussians | iterations | PSNR dB | SSIM | perceptual | PLY MB "
          "| DB images MB | train s | commit | localize settings | queries | found | PE-SR | s / query | ambiguous |")


def _inputs(m: dict[str, Any]) -> list[str]:
    keys = (ref.get("key") if isinstance(ref, dict) else ref for ref in m.get("inputs", {}).values())
    return [k for k in keys if isinstance(k, str)]


def _upstream(ms: dict[str, dict[str, Any]], key: str, stage: str) -> str | None:
    """The key of the nearest ``stage`` artefact among the inputs of ``key`` (depth first)."""
    for k in _inputs(ms[key]):
        if k in ms:
            if ms[k]["stage"] == stage:
                return k
            found = _upstream(ms, k, stage)
            if found:
                return found
    return None


@functools.cache
def _localize_defaults() -> dict[str, Any]:
    from pipeline.config import config_to_dict, flatten
    from pipeline.stages.localize import LocalizeConfig

    return flatten(config_to_dict(LocalizeConfig()))


def changed_settings(config: dict[str, Any]) -> str:
    """The localize settings of a manifest's config that differ from :class:`LocalizeConfig`'s defaults."""
    from pipeline.config import flatten

    default, got = _localize_defaults(), flatten(config)
    return ", ".join(f"{k}={got[k]}" for k in sorted(got) if k in default and got[k] != default[k]) or "defaults"


def rows(cache_dir: Path, envs: list[str] | None = None) -> list[str]:
    """The table's rows (without the header), sorted by env, DB size and Gaussians."""
    from pipeline.artefacts.splat import read_info, read_metadata
    from pipeline.core.cache import Cache
    from pipeline.io.schemas import pb

    cache = Cache(cache_dir)
    arts = {a.key: a for a in cache.iter_artefacts() if a.stage != "?"}
    ms = {k: dict(a.manifest) for k, a in arts.items()}
    out: list[tuple[tuple[Any, ...], str]] = []
    db_bytes_of: dict[str, int] = {}  # explore key -> bytes of its DB images (maps of one DB read them once)
    for key, art in arts.items():
        if art.stage != "splat":
            continue
        ex, sc = _upstream(ms, key, "explore"), _upstream(ms, key, "scene")
        env = str(ms[sc]["components"]["config"].get("env", "?")) if sc else "?"
        if envs and env not in envs:
            continue
        db = int(ms[ex]["components"]["config"]["db_size"]) if ex else 0
        with art.open() as r:
            info, meta = read_info(r), read_metadata(r)
        heldout = meta.get("heldout", {})
        cap = meta.get("capacity", {})
        area = f"{cap['mapped_area_m2']:.0f}" if "mapped_area_m2" in cap else "-"
        budget = str(cap.get("cap_max", meta.get("train_config", {}).get("cap_max", "-")))
        if ex and ex not in db_bytes_of:
            with arts[ex].open() as r:
                db_bytes_of[ex] = sum(len(m.data) for _, m in r.messages("/camera/image"))
        db_bytes = db_bytes_of.get(ex, 0) if ex else 0
        base = (f"| {env} | {db} | {area} | {budget} | {info.num_gaussians} | {info.iterations} | "
                f"{info.heldout_psnr:.2f} | {info.heldout_ssim:.3f} | {float(heldout.get('perceptual', 'nan')):.3f} | "
                f"{info.ply_bytes / 1e6:.1f} | {db_bytes / 1e6:.1f} | "
                f"{float(ms[key]['timings'].get('seconds', 0)):.0f} | "
                f"{str(ms[key].get('git', {}).get('commit', '-'))[:7]}")
        locs = sorted((changed_settings(m["components"]["config"]), k) for k, m in ms.items()
                      if m["stage"] == "localize" and key in _inputs(m))
        sort = (env, db, info.num_gaussians)
        if not locs:
            out.append((sort, base + " | - | - | - | - | - | - |"))
        for settings, lk in locs:
            with arts[lk].open() as r:
                est = r.read_all("/localize/estimates", pb.PoseEstimate)
            both: dict[int, bool] = {}
            for e in est:
                both[e.episode] = both.get(e.episode, True) and e.pe_success
            n = len(est)
            secs = float(ms[lk]["timings"].get("seconds", 0)) / max(n, 1)
            out.append((sort, base + f" | {settings} | {n} | {sum(e.pe_success for e in est)} | "
                              f"{sum(both.values())}/{len(both)} = {sum(both.values()) / max(len(both), 1):.2f} | "
                              f"{secs:.1f} | {sum(e.ambiguous for e in est)} |"))
    return [row for _, row in sorted(out, key=lambda t: t[0])]


def main(argv: list[str] | None = None) -> int:
    """Print the table; returns the exit code (2 when the cache holds no splat)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--env", action="append", default=None, help="only these envs (repeat)")
    a = ap.parse_args(argv)
    found = rows(a.cache, a.env)
    if not found:
        print(f"map_cells: no splat artefact in {a.cache}", file=sys.stderr)
        return 2
    print(HEADER)
    print("|" + "---|" * (HEADER.count("|") - 1))
    print("\n".join(found))
    return 0


if __name__ == "__main__":
    sys.exit(main())
