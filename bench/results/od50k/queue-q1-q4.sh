#!/usr/bin/env bash
# one queue of the 50,000-step OpenDrawer grid (several may share runs/od50k)
cd "$(dirname "$0")/../../.."
RUNS=runs/od50k SEEDS="0 1 2 3 4" STEPS=50000 EVAL_EVERY=5000 CURVE_EPISODES=20 \
  TRAIN_ARGS="--checkpoint-every 2500" \
  PPRL_BIN="${PPRL_BIN:-runs/bin-00d2e32}" PPRL_PARALLEL=1 bash scripts/learn_dart.sh open_drawer aux pprl pointnet
