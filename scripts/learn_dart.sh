#!/usr/bin/env bash
# The learning runs behind bench/RESULTS.md's DART figures: SAC with a point-cloud encoder on a DART task,
# over seeds, one core per run, PPRL_PARALLEL runs at a time (default 2). A run whose log has train's final line
# is skipped, so the script can be restarted. Results go to runs/<task>/<encoder>_s<seed>/ (eval.csv,
# losses.csv, curve.svg, checkpoints, log.txt), with an evaluation every EVAL_EVERY steps (default 1,000) of
# CURVE_EPISODES episodes (default 10); then each run's policy is evaluated on the training and held-out
# geometries (examples/evaluate, EVAL_EPISODES episodes per run, default 50, each run on episodes of its own) and
# tools/summarize_runs.py tabulates the runs and draws the curves (mean over runs, 95 % band).
# Usage: scripts/learn_dart.sh TASK [ENCODER...] (default encoders: pprl), with SEEDS="0 1 2" and STEPS=N (default:
# the task's budget) in the environment; TRAIN_ARGS="..." adds arguments to every train command (e.g.
# "--demos 3000 --demo-share 0.5"), and RUNS=DIR puts the runs in DIR instead of runs/<task>. Needs
# scripts/setup.sh --with-dart.
# In pieces: with "--checkpoint-every N" in TRAIN_ARGS, a run that was stopped (its log has no "final:" line) resumes
# from its last checkpoint (train --resume, same STEPS: the learning-rate schedule spans the planned budget) instead
# of starting again; its log.txt gains a section per piece. Several queues may share one RUNS folder (e.g. one
# started later, on a core that came free): each run is locked (flock) by the queue that runs it, the others pass
# it by. The evaluation and summary run only once every run of the grid has finished. PPRL_BIN=DIR uses the train
# and evaluate binaries in DIR (e.g. a copy, so that the build folder can be rebuilt meanwhile) instead of building.
set -euo pipefail
cd "$(dirname "$0")/.."
task=${1:?usage: scripts/learn_dart.sh TASK [ENCODER...]}
shift
encoders=("$@")
[ ${#encoders[@]} -gt 0 ] || encoders=(pprl)
if [ -n "${PPRL_BIN:-}" ]; then
  bin=$PPRL_BIN
  [ -x "$bin/train" ] && [ -x "$bin/evaluate" ] || { echo "PPRL_BIN=$bin has no train and evaluate binaries" >&2; exit 2; }
else
  build=${PPRL_BUILD_DIR:-build/run}
  cmake -S . -B "$build" -DCMAKE_BUILD_TYPE=Release -DPPRL_DART=ON > /dev/null
  cmake --build "$build" -j"${PPRL_JOBS:-2}" --target train evaluate
  bin=$build/examples/dart
fi
seeds=${SEEDS:-0 1 2}
steps_arg=()
[ -z "${STEPS:-}" ] || steps_arg=(--steps "$STEPS")
read -r -a extra_args <<< "${TRAIN_ARGS:-}"
steps_arg+=("${extra_args[@]}")
dir=${RUNS:-runs/$task}
# seed by seed, every encoder of a seed before the next seed: a queue stopped early leaves whole comparisons
jobs=()
for seed in $seeds; do
  for enc in "${encoders[@]}"; do
    jobs+=("$enc:$seed")
  done
done
finished() { grep -qs "^final:" "$1/log.txt"; }  # a run's log ends with train's final line
run_one() {
  local enc=${1%%:*} seed=${1##*:}
  local out=$dir/${enc}_s${seed}
  if finished "$out"; then
    echo "== $out: done"
    return
  fi
  mkdir -p "$dir"
  # the lock is held while this function runs (and let go when its process ends, however it ends)
  exec {lock}> "$dir/.${enc}_s${seed}.lock"
  if ! flock -n "$lock"; then
    echo "== $out: being run by another queue"
    return
  fi
  local resume=()
  if [ -f "$out/training_state.safetensors" ] && [ -f "$out/log.txt" ]; then
    resume=(--resume)
    echo "== $out: resumed $(date +%T)"
    echo "== resumed $(date -u +%FT%TZ)" >> "$out/log.txt"
  else
    rm -rf "$out"
    mkdir -p "$out"
    echo "== $out: started $(date +%T)"
    : > "$out/log.txt"
  fi
  OMP_NUM_THREADS=1 "$bin/train" --task "$task" --encoder "$enc" --seed "$seed" "${steps_arg[@]}" --out "$out" \
    --eval-every "${EVAL_EVERY:-1000}" --eval-episodes "${CURVE_EPISODES:-10}" --quiet "${resume[@]}" >> "$out/log.txt" 2>&1 || { echo "== $out: FAILED (see $out/log.txt)"; return 1; }
  echo "== $out: $(grep '^final:' "$out/log.txt")"
}
export -f finished run_one
export task bin dir
export STEPS_ARG="${steps_arg[*]:-}"
printf '%s\n' "${jobs[@]}" | xargs -P "${PPRL_PARALLEL:-2}" -I{} bash -c 'steps_arg=($STEPS_ARG); run_one "$@"' _ {}
for seed in $seeds; do
  for enc in "${encoders[@]}"; do
    if ! finished "$dir/${enc}_s${seed}"; then
      echo "== $dir/${enc}_s${seed} has not finished (another queue may be running it): no evaluation yet"
      exit 0
    fi
  done
done
exec {evaluating}> "$dir/.evaluation.lock"
if ! flock -n "$evaluating"; then
  echo "== another queue is evaluating the runs"
  exit 0
fi
echo "== evaluation of every run's final policy, training and held-out geometries"
for enc in "${encoders[@]}"; do
  runs=()
  for seed in $seeds; do runs+=("$dir/${enc}_s${seed}"); done
  for geo in train held_out; do
    OMP_NUM_THREADS=1 "$bin/evaluate" --geometry "$geo" --episodes "${EVAL_EPISODES:-50}" \
      --csv "$dir/${enc}_eval_${geo}.csv" "${runs[@]}" | tee "$dir/${enc}_eval_${geo}.txt"
  done
done
if ! /usr/bin/python3 -c "import numpy" 2> /dev/null; then
  echo "== no summary: tools/summarize_runs.py needs numpy (scripts/setup.sh --with-torch installs it)"
  exit 0
fi
echo "== curves: the mean over runs with its 95 % interval as a band (tools/summarize_runs.py)"
/usr/bin/python3 tools/summarize_runs.py "$dir" --metric success --svg "$dir/curves.svg" \
  | tee "$dir/summary.md"
