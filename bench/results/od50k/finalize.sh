#!/usr/bin/env bash
# evaluate and summarize the finished runs of runs/od50k, OpenDrawer at 50,000 steps (scripts/summarize_finished.sh),
# into bench/results/od50k, which keeps every finished run's record (the grid runs over several machines; the runs of
# an earlier one are summarized from their records here); the queues are bench/results/od50k/queue-*.sh
set -euo pipefail
cd "$(dirname "$0")/../../.."
PPRL_BIN=${PPRL_BIN:-runs/bin-927da4a} bash scripts/summarize_finished.sh runs/od50k bench/results/od50k \
  $(ls runs/od50k-q*.log 2> /dev/null)
