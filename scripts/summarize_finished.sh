#!/usr/bin/env bash
# Evaluate and summarize the finished runs of a grid that scripts/learn_dart.sh is still running (or that was
# stopped between pieces, or that goes on over several machines): a run counts once its log has train's final
# line, so a run in progress stays out of the tables.
#
# OUT keeps a record of every finished run, so that the grid's summary survives the RUNS folder (which is not
# kept: a grid run in pieces on several machines loses the runs of the earlier ones): OUT/<run>-log.txt,
# -losses.csv, -timing.txt, OUT/<run>.csv (its curve, a copy of eval.csv) and a folder OUT/<run>/ with its final
# policy (policy.safetensors, which examples/evaluate takes as a run folder) and its evaluations on each geometry
# (eval_<geometry>.csv and .txt, evaluate's --csv file and output). A run that OUT records as finished and that is
# not in RUNS is summarized from that record (its policy is evaluated again if OUT/<run>/ has it, else its recorded
# evaluations are used as they are).
#
# Every finished run's policy plays EVAL_EPISODES episodes (default 50) on each geometry of GEOMETRIES (default
# "held_out train"), each run on episodes drawn from its own seed, so evaluating runs one by one gives the numbers
# that evaluating them together gives, and evaluating a run again gives the same numbers. tools/summarize_runs.py
# then tabulates the finished runs' curves and evaluations into OUT/summary.md and draws OUT.svg (where numpy is
# installed); OUT/<encoder>_eval_<geometry>.csv and .txt join the runs' evaluations per encoder.
# Usage: scripts/summarize_finished.sh RUNS OUT [QUEUE_LOG...] (each queue log is copied into OUT under its own
# name); PPRL_BIN=DIR uses the evaluate binary in DIR (default build/release/examples/dart).
set -euo pipefail
cd "$(dirname "$0")/.."
R=${1:?usage: scripts/summarize_finished.sh RUNS OUT [QUEUE_LOG...]}
B=${2:?usage: scripts/summarize_finished.sh RUNS OUT [QUEUE_LOG...]}
B=${B%/}
shift 2
bin=${PPRL_BIN:-build/release/examples/dart}
[ -x "$bin/evaluate" ] || { echo "no evaluate binary in $bin (set PPRL_BIN)" >&2; exit 2; }
read -r -a geometries <<< "${GEOMETRIES:-held_out train}"
finished() { grep -qs '^final:' "$1"; }  # a log with train's final line, as scripts/learn_dart.sh
mkdir -p "$B"
# 1. the finished runs of RUNS go into OUT's records
for d in "$R"/*_s*/; do
  [ -d "$d" ] || continue
  d=${d%/}; n=$(basename "$d")
  finished "$d/log.txt" || continue
  [ -f "$d/policy.safetensors" ] || { echo "$d has finished but has no policy.safetensors" >&2; exit 1; }
  mkdir -p "$B/$n"
  cp "$d/policy.safetensors" "$B/$n/policy.safetensors"
  cp "$d/eval.csv" "$B/$n.csv"
  cp "$d/log.txt" "$B/$n-log.txt"; cp "$d/losses.csv" "$B/$n-losses.csv"
  [ ! -f "$d/timing.txt" ] || cp "$d/timing.txt" "$B/$n-timing.txt"
done
# 2. every recorded run: its evaluations (again where its policy is there), one run at a time, the geometries at once
runs=()
for log in "$B"/*_s*-log.txt; do
  [ -f "$log" ] || continue
  n=$(basename "$log" -log.txt)
  finished "$log" || continue
  runs+=("$n")
  if [ -f "$B/$n/policy.safetensors" ]; then
    pids=()
    for geo in "${geometries[@]}"; do
      OMP_NUM_THREADS=1 "$bin/evaluate" --geometry "$geo" --episodes "${EVAL_EPISODES:-50}" \
        --csv "$B/$n/eval_$geo.csv" "$B/$n" > "$B/$n/eval_$geo.txt" &
      pids+=($!)
    done
    for p in "${pids[@]}"; do wait "$p" || { echo "evaluate of $B/$n failed (see $B/$n/eval_*.txt)" >&2; exit 1; }; done
  else
    for geo in "${geometries[@]}"; do
      [ -f "$B/$n/eval_$geo.csv" ] || { echo "$B/$n has neither a policy nor an evaluation on $geo" >&2; exit 1; }
    done
  fi
done
[ ${#runs[@]} -gt 0 ] || { echo "no finished run in $R or $B" >&2; exit 1; }
# 3. the evaluations per encoder, and the summary
T=$(mktemp -d)
trap 'rm -rf "$T"' EXIT
S=$T/$(basename "$B")   # the summary names the grid after this folder
mkdir -p "$S"
mapfile -t encoders < <(for n in "${runs[@]}"; do echo "${n%_s*}"; done | sort -u)
for enc in "${encoders[@]}"; do
  for geo in "${geometries[@]}"; do
    first=1
    for n in "${runs[@]}"; do
      [ "${n%_s*}" = "$enc" ] || continue
      if [ $first = 1 ]; then head -n 1 "$B/$n/eval_$geo.csv"; first=0; fi
      tail -n +2 "$B/$n/eval_$geo.csv"
    done > "$S/${enc}_eval_$geo.csv"
    for n in "${runs[@]}"; do
      [ "${n%_s*}" != "$enc" ] || cat "$B/$n/eval_$geo.txt"
    done > "$S/${enc}_eval_$geo.txt"
  done
done
cp "$S"/*_eval_* "$B/"
for n in "${runs[@]}"; do cp "$B/$n.csv" "$S/$n.csv"; done
if /usr/bin/python3 -c "import numpy" 2> /dev/null; then
  /usr/bin/python3 tools/summarize_runs.py "$S" --metric success --svg "$B.svg" --copy "$B" > "$B/summary.md"
else
  echo "no summary: tools/summarize_runs.py needs numpy (scripts/setup.sh --with-torch installs it)" >&2
fi
for q in "$@"; do cp "$q" "$B/$(basename "$q")"; done
cat "$B"/*_eval_held_out.txt
