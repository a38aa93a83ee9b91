"""Profile the pose search of a cached localize run (results of 2026-12-25, issue #17).

Usage::

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python datasets/results/search-cull-2026-12-25/profile_search.py CACHE [ENV]

Takes the first localize artefact in CACHE (of ENV when given) that rendered the splat uncut
(``render_opacity_min`` 0), rebuilds its pose searcher from the cached splat, explore and episodes artefacts, and
profiles 3 start-image searches (cProfile, cumulative order).
"""

from __future__ import annotations

import cProfile
import glob
import json
import pstats
import sys
import time
from pathlib import Path
from typing import Any

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import torch

from pipeline.artefacts import episodes as episodes_art
from pipeline.artefacts.explore import read_explore
from pipeline.artefacts.splat import pose_searcher
from pipeline.io.mcap_io import McapReader
from pipeline.stages.localize import LocalizeConfig


def _key(ref: Any) -> str:
    return str(ref["key"] if isinstance(ref, dict) else ref)


def main(cache: str, env: str | None) -> None:
    torch.set_num_threads(1)
    ms = {p: json.load(open(p)) for p in glob.glob(f"{cache}/objects/*/*/manifest.json")}
    by_key = {m["key"]: p for p, m in ms.items()}
    env_of = {m["key"]: m["components"]["config"].get("env") for m in ms.values() if m["stage"] == "scene"}
    locs = [p for p, m in ms.items() if m["stage"] == "localize"
            and m["components"]["config"].get("render_opacity_min", 0.0) == 0.0
            and (env is None or env in {env_of.get(_key(v)) for v in m["inputs"].values()})]
    inputs = ms[locs[0]]["inputs"]

    def artefact(name: str) -> Path:
        p = by_key[_key(inputs[name])]
        return Path(p).parent / ms[p]["artefact_name"]

    with McapReader(artefact("explore")) as r:
        ex = read_explore(r)
    with McapReader(artefact("episodes")) as r:
        images = episodes_art.read_images(r, "start")
    t0 = time.perf_counter()
    with McapReader(artefact("splat")) as r:
        searcher = pose_searcher(r, ex, LocalizeConfig(), coarse=True)
    print(f"setup and coarse bank {time.perf_counter() - t0:.1f} s")
    queries = list(images.values())[:3] if isinstance(images, dict) else list(images)[:3]
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    for im in queries:
        searcher.search(im)
    prof.disable()
    print(f"{(time.perf_counter() - t0) / len(queries):.2f} s per query")
    pstats.Stats(prof).sort_stats("cumulative").print_stats(35)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else None)
