#!/usr/bin/env bash
# while runs of runs/push50k were still going, and once they had all finished: evaluate every finished run (a run's
# episodes come from its own seed, so an evaluated run gives the same numbers again), summarize only the finished
# runs, copy them to bench/results/push50k (scripts/summarize_finished.sh)
set -euo pipefail
cd "$(dirname "$0")/../../.."
PPRL_BIN=runs/bin-00d2e32 bash scripts/summarize_finished.sh runs/push50k bench/results/push50k \
  runs/push50k-q1.log runs/push50k-q2b.log runs/push50k-q3.log runs/push50k-q4.log runs/push50k-q5.log \
  runs/push50k-q6.log runs/push50k-q7.log
