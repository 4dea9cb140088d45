#!/usr/bin/env bash
# The baselines beside the trained agents in bench/RESULTS.md: the random policy (actions uniform in [-1, 1]) and
# the zero-action policy (every joint held still) on each DART task's held-out geometries, RUNS runs (default 3)
# of EPISODES episodes each (default 50), each run on episodes of its own (examples/evaluate --policy).
# Writes bench/results/baselines/<task>_<policy>_held_out.{txt,csv} (OUT overrides the folder).
# Usage: scripts/baselines_dart.sh [TASK...] (default: reach push open_drawer). Needs scripts/setup.sh --with-dart.
set -euo pipefail
cd "$(dirname "$0")/.."
tasks=("$@")
[ ${#tasks[@]} -gt 0 ] || tasks=(reach push open_drawer)
build=${PPRL_BUILD_DIR:-build/run}
out=${OUT:-bench/results/baselines}
cmake -S . -B "$build" -DCMAKE_BUILD_TYPE=Release -DPPRL_DART=ON > /dev/null
cmake --build "$build" -j"${PPRL_JOBS:-2}" --target evaluate
mkdir -p "$out"
lscpu > "$out/lscpu.txt"
for task in "${tasks[@]}"; do
  for policy in random zero; do
    echo "== $task, $policy policy, held-out geometries"
    OMP_NUM_THREADS=1 "$build/examples/dart/evaluate" --policy "$policy" --task "$task" --geometry held_out \
      --runs "${RUNS:-3}" --episodes "${EPISODES:-50}" --csv "$out/${task}_${policy}_held_out.csv" \
      | tee "$out/${task}_${policy}_held_out.txt"
  done
done
