"""Run the pose search of one cached map on its episodes' start and goal images and print each estimate
(results of 2026-12-25, issue #17): run it once per code version (PYTHONPATH) on the same cache to compare.

Usage::

    OMP_WAIT_POLICY=PASSIVE PYTHONPATH=WORKTREE .venv/bin/python search_ab.py CACHE OUT.jsonl [N]

CACHE must hold one splat, explore and episodes artefact (``pipeline run splat`` and ``pipeline run episodes``
of one env and DB size). The searcher is built as ``localize`` builds it (``LocalizeConfig()`` defaults, coarse
lattice included), and the first N episodes' start then goal images are searched (all when N is left out).
Each line of OUT.jsonl: role, episode, x, y, yaw, loss, confidence, seconds.
"""

from __future__ import annotations

import glob
import json
import sys
import time
from pathlib import Path

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

from pipeline.artefacts import episodes as episodes_art
from pipeline.artefacts.explore import read_explore
from pipeline.artefacts.splat import pose_searcher
from pipeline.core.threads import settle_threads
from pipeline.io.mcap_io import McapReader
from pipeline.stages.localize import LocalizeConfig


def artefact(cache: str, stage: str) -> Path:
    found = [Path(p).parent / m["artefact_name"] for p in glob.glob(f"{cache}/objects/*/*/manifest.json")
             if (m := json.load(open(p)))["stage"] == stage]
    if len(found) != 1:
        raise SystemExit(f"{cache}: expected one {stage} artefact, found {len(found)}")
    return found[0]


def main(cache: str, out: str, n: int | None) -> None:
    threads = settle_threads()
    with McapReader(artefact(cache, "explore")) as r:
        ex = read_explore(r)
    with McapReader(artefact(cache, "episodes")) as r:
        images = {role: episodes_art.read_images(r, role) for role in ("start", "goal")}
    t0 = time.perf_counter()
    with McapReader(artefact(cache, "splat")) as r:
        searcher = pose_searcher(r, ex, LocalizeConfig(), coarse=True)
    print(f"{threads} torch threads; setup and coarse bank {time.perf_counter() - t0:.1f} s", flush=True)
    with open(out, "w") as f:
        for role, ims in images.items():
            for e in sorted(ims)[:n]:
                t0 = time.perf_counter()
                est = searcher.search(ims[e])
                row = {"role": role, "episode": e, "x": est.x, "y": est.y, "yaw": est.yaw, "loss": est.loss,
                       "confidence": est.confidence, "seconds": round(time.perf_counter() - t0, 2)}
                f.write(json.dumps(row) + "\n")
                print(row, flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else None)
