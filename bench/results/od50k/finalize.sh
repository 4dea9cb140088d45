#!/usr/bin/env bash
# evaluate and summarize the finished runs of runs/od50k, OpenDrawer at 50,000 steps (scripts/summarize_finished.sh),
# into bench/results/od50k; the queues are runs/od50k-cmd.sh (bench/results/od50k/queue.sh)
set -euo pipefail
cd "$(dirname "$0")/../../.."
PPRL_BIN=runs/bin-00d2e32 bash scripts/summarize_finished.sh runs/od50k bench/results/od50k runs/od50k-q*.log
