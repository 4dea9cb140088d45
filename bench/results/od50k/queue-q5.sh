#!/usr/bin/env bash
# one queue of the 50,000-step OpenDrawer grid, session of 2026-12-25: PPRL+Aux seed 1, then PointNet seed 0
cd "$(dirname "$0")/../../.."
C=(env RUNS=runs/od50k STEPS=50000 EVAL_EVERY=5000 CURVE_EPISODES=20 TRAIN_ARGS="--checkpoint-every 2500" PPRL_BIN="${PPRL_BIN:-runs/bin-927da4a}" PPRL_PARALLEL=1)
"${C[@]}" SEEDS=1 bash scripts/learn_dart.sh open_drawer aux
"${C[@]}" SEEDS=0 bash scripts/learn_dart.sh open_drawer pointnet
