#!/usr/bin/env bash
# Train the shipped NoMaD checkpoint (lite config: frozen ImageNet Lite0 trunk, trained on goal drives) with the
# `vnm` stage and copy it, with the training MCAP, to datasets/checkpoints/; then measure its success rate
# following ground-truth rendered targets (oracle) on held-out envs.
# Usage: tools/train_vnm.sh [CACHE_DIR]   (default /tmp/vnm-train; ~25 min on 2 shared cores)
set -euo pipefail
cd "$(dirname "$0")/.."
CACHE="${1:-/tmp/vnm-train}"
export OMP_WAIT_POLICY=PASSIVE
TRAIN=(-p vnm.checkpoint=none -p vnm.num_scenes=64 -p vnm.traj_len=400 -p vnm.steps=6000 -p vnm.batch_size=64
       -p vnm.alpha=0.01 -p vnm.mask_distance_loss=true)
.venv/bin/pipeline run vnm "${TRAIN[@]}" --cache "$CACHE"
ART="$(.venv/bin/pipeline show vnm "${TRAIN[@]}" --json --cache "$CACHE" \
       | .venv/bin/python -c 'import json,sys; print(json.load(sys.stdin)["artefact"])')"
mkdir -p datasets/checkpoints
cp "$(dirname "$ART")/nomad.pt" datasets/checkpoints/nomad.pt
cp "$ART" datasets/checkpoints/vnm.mcap
ls -l datasets/checkpoints
# Held-out evaluation (oracle targets = simulator renders along the true shortest path).
.venv/bin/pipeline run rollout -p env=tiny -p method=oracle -p trials=10 -p max_steps=300 --cache "$CACHE"
.venv/bin/pipeline run rollout -p env=small -p method=oracle -p trials=5 -p max_steps=500 --cache "$CACHE"
