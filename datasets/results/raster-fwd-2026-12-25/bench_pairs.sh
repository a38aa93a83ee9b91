#!/bin/bash
# Before/after pairs of the rasterizer benchmark, alternating, on an otherwise idle machine.
# Run from a checkout of the change; OLD is a worktree of the commit before it (f5e59c2) with .venv linked.
set -e
NEW=$(git rev-parse --show-toplevel)
OLD=${OLD:?set OLD to a worktree at f5e59c2}
for r in 1 2 3; do
  for d in "$OLD" "$NEW"; do
    echo "run $r $(git -C "$d" rev-parse --short HEAD)"
    (cd "$d" && OMP_WAIT_POLICY=PASSIVE PYTHONPATH=$d .venv/bin/python tools/bench_raster.py --iters 5 --sizes 320x180 | tail -1)
  done
done
