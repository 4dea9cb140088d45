#!/usr/bin/env bash
# The learning runs behind bench/RESULTS.md's pendulum figures: SAC on Pendulum-v1 from its state (the zoo's
# and rl-tools' settings) and on the point-cloud pendulum with the small PPRL encoder (masked and reference
# padding), PPRL+Aux and the PointNet baseline, over seeds, one core each, one run at a time. A run whose
# eval.csv already reaches its budget is skipped, so the script can be restarted. Results go to
# runs/pendulum/<encoder>_s<seed>/ (eval.csv, losses.csv, checkpoints, log); tools/summarize_runs.py turns them
# into the tables and the plot. Usage: scripts/learn_pendulum.sh [ENCODER...] (default: all), with
# SEEDS="0 1 2" and STEPS=20000 in the environment to change the seeds and the budget.
set -euo pipefail
cd "$(dirname "$0")/.."
cmake -S . -B build/run -DCMAKE_BUILD_TYPE=Release -DPPRL_BUILD_TESTS=OFF -DPPRL_BUILD_BENCHMARKS=OFF > /dev/null
cmake --build build/run -j"${PPRL_JOBS:-2}" --target train_pendulum
seeds=${SEEDS:-0 1 2}
steps=${STEPS:-20000}
encoders=("$@")
[ ${#encoders[@]} -gt 0 ] || encoders=(state pprl pprl-ref aux pointnet state-rltools)
for enc in "${encoders[@]}"; do
  for seed in $seeds; do
    out=runs/pendulum/${enc}_s${seed}
    if [ -f "$out/eval.csv" ] && tail -1 "$out/eval.csv" | grep -q "^${steps},"; then
      echo "== $out: done"
      continue
    fi
    echo "== $out"
    rm -rf "$out"
    mkdir -p "$out"
    OMP_NUM_THREADS=1 ./build/run/examples/train_pendulum --encoder "$enc" --seed "$seed" --steps "$steps" \
      --out "$out" --quiet | tee "$out/log.txt"
  done
done
