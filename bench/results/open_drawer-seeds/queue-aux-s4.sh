#!/usr/bin/env bash
cd /work/main
echo "od start $(date +%T)"
RUNS=runs/open_drawer SEEDS="0 1 2 3 4" STEPS=15000 PPRL_BIN=runs/bin-ceb614b PPRL_PARALLEL=1 bash scripts/learn_dart.sh open_drawer aux
echo "od end $(date +%T)"
bash runs/push50k-cmd.sh
