#!/usr/bin/env bash
# Train the shipped NoMaD checkpoint (lite-corr config: frozen ImageNet Lite0 trunk, kinematic action range) with the
# `vnm` stage, in two runs: 15,000 steps on tracking drives with DART noise in train-0..95
# (datasets/checkpoints/recipe-kinematic-15k.toml -> nomad-kinematic-15k.pt), then 3,000 steps from it on the same
# drives with arc labels for in-place turns and no action loss on stop labels short of the goal
# (datasets/checkpoints/recipe-arc-mask-ft.toml -> nomad.pt).
# Copy them, with the training MCAP, to datasets/checkpoints/, then measure it with the tracking benchmark on the
# validation scenes (val-0..7, 5 episodes each: the numbers every default is chosen on).
# Usage: tools/train_vnm.sh [CACHE_DIR] [RESUME_DIR]   (about 2 h 30 min on 2 cores; the first run's training state
# is kept in RESUME_DIR, so an interrupted run goes on where it stopped when started again)
set -euo pipefail
shopt -s inherit_errexit  # a failed run inside $(train ...) stops the script there
cd "$(dirname "$0")/.."
CACHE="${1:-/tmp/vnm-train}"
RESUME="${2:-$CACHE/resume}"
export OMP_WAIT_POLICY=PASSIVE
# Train one recipe (or find it cached) and print its vnm artefact's path.
train() {
  .venv/bin/pipeline run vnm "$@" --cache "$CACHE" --executor process -j 2 >&2
  .venv/bin/pipeline show vnm "$@" --json --cache "$CACHE" \
    | .venv/bin/python -c 'import json,sys; print(json.load(sys.stdin)["artefact"])'
}
mkdir -p datasets/checkpoints
ART="$(train --config datasets/checkpoints/recipe-kinematic-15k.toml -p "vnm.resume_dir=$RESUME")"
cp "$(dirname "$ART")/nomad.pt" datasets/checkpoints/nomad-kinematic-15k.pt
ART="$(train --config datasets/checkpoints/recipe-arc-mask-ft.toml)"
cp "$(dirname "$ART")/nomad.pt" datasets/checkpoints/nomad.pt
cp "$ART" datasets/checkpoints/vnm.mcap
ls -l datasets/checkpoints
# Validation (never the test envs small/medium/large: those are run once per shipped checkpoint, to report).
.venv/bin/python tools/bench_tracking.py --cache "$CACHE" --checkpoint datasets/checkpoints/nomad.pt
