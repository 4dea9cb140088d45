#!/usr/bin/env bash
# The baselines beside the trained agents in bench/RESULTS.md, on each DART task's held-out geometries
# (examples/evaluate --policy, each run on episodes of its own):
#   random    actions uniform in [-1, 1], RUNS runs (default 3) of EPISODES episodes each (default 50)
#   zero      every joint held still, the same runs
#   scripted  the task's scripted solver (reads the simulator's true state: the upper baseline),
#             SCRIPTED_RUNS runs (default 1) of SCRIPTED_EPISODES episodes (default 100)
# POLICIES picks which (default: random zero scripted). Writes bench/results/baselines/<task>_<policy>_held_out.
# {txt,csv} (OUT overrides the folder) and lscpu.txt. Usage: scripts/baselines_dart.sh [TASK...] (default: reach
# push open_drawer). Needs scripts/setup.sh --with-dart.
set -euo pipefail
cd "$(dirname "$0")/.."
tasks=("$@")
[ ${#tasks[@]} -gt 0 ] || tasks=(reach push open_drawer)
read -r -a policies <<< "${POLICIES:-random zero scripted}"
build=${PPRL_BUILD_DIR:-build/run}
out=${OUT:-bench/results/baselines}
cmake -S . -B "$build" -DCMAKE_BUILD_TYPE=Release -DPPRL_DART=ON > /dev/null
cmake --build "$build" -j"${PPRL_JOBS:-2}" --target evaluate
mkdir -p "$out"
lscpu > "$out/lscpu.txt"
for task in "${tasks[@]}"; do
  for policy in "${policies[@]}"; do
    runs=${RUNS:-3} episodes=${EPISODES:-50}
    if [ "$policy" = scripted ]; then runs=${SCRIPTED_RUNS:-1} episodes=${SCRIPTED_EPISODES:-100}; fi
    echo "== $task, $policy policy, held-out geometries"
    OMP_NUM_THREADS=1 "$build/examples/dart/evaluate" --policy "$policy" --task "$task" \
      --geometry held_out --runs "$runs" --episodes "$episodes" --csv "$out/${task}_${policy}_held_out.csv" \
      | tee "$out/${task}_${policy}_held_out.txt"
  done
done
