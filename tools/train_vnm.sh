#!/usr/bin/env bash
# Train the shipped NoMaD checkpoint (lite config: frozen ImageNet Lite0 trunk, trained on goal drives) with the
# `vnm` stage and copy it, with the training MCAP, to datasets/checkpoints/; then measure its success rate
# following ground-truth rendered targets (oracle) on held-out envs.
# Usage: tools/train_vnm.sh [CACHE_DIR]   (default /tmp/vnm-train; ~1 h on 2 shared cores)
set -euo pipefail
cd "$(dirname "$0")/.."
CACHE="${1:-/tmp/vnm-train}"
export OMP_WAIT_POLICY=PASSIVE
COMMON=(-p vnm.checkpoint=none -p vnm.traj_len=400 -p vnm.steps=6000 -p vnm.batch_size=64 -p vnm.alpha=0.01
        -p vnm.mask_distance_loss=true --cache "$CACHE")
artefact() {
  .venv/bin/pipeline show vnm "$@" --json | .venv/bin/python -c 'import json,sys; print(json.load(sys.stdin)["artefact"])'
}
# Stage 1: 64 training scenes from a seeded random initialisation.
STAGE1=(-p vnm.num_scenes=64 "${COMMON[@]}")
.venv/bin/pipeline run vnm "${STAGE1[@]}"
mkdir -p "$CACHE/init"
cp "$(dirname "$(artefact "${STAGE1[@]}")")/nomad.pt" "$CACHE/init/stage1.pt"
# Stage 2: fine-tune on 96 scenes at half the learning rate.
STAGE2=(-p vnm.num_scenes=96 -p vnm.init="$CACHE/init/stage1.pt" -p vnm.lr=1.5e-4 "${COMMON[@]}")
.venv/bin/pipeline run vnm "${STAGE2[@]}"
ART="$(artefact "${STAGE2[@]}")"
mkdir -p datasets/checkpoints
cp "$(dirname "$ART")/nomad.pt" datasets/checkpoints/nomad.pt
cp "$ART" datasets/checkpoints/vnm.mcap
ls -l datasets/checkpoints
# Held-out evaluation (oracle targets = simulator renders along the true shortest path).
.venv/bin/pipeline run rollout -p env=tiny -p method=oracle -p trials=10 -p max_steps=300 --cache "$CACHE"
.venv/bin/pipeline run rollout -p env=small -p method=oracle -p trials=5 -p max_steps=500 --cache "$CACHE"
