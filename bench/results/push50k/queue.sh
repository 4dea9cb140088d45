#!/usr/bin/env bash
# one queue of the 50,000-step Push grid (several may share runs/push50k)
cd /work/main
RUNS=runs/push50k SEEDS="0 1 2 3 4" STEPS=50000 EVAL_EVERY=5000 CURVE_EPISODES=20 \
  TRAIN_ARGS="--control tip --demos 3000 --demo-noise 0.1 --demo-share 0.5 --checkpoint-every 2500" \
  PPRL_BIN=runs/bin-00d2e32 PPRL_PARALLEL=1 bash scripts/learn_dart.sh push_behind aux pprl pointnet
