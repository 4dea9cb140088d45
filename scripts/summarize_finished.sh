#!/usr/bin/env bash
# Evaluate and summarize the finished runs of a grid that scripts/learn_dart.sh is still running (or that was
# stopped between pieces): a run counts once its log has train's final line, so a run in progress stays out of
# the tables. Every finished run's policy plays EVAL_EPISODES episodes (default 50) on each geometry of GEOMETRIES
# (default "held_out train"), each run on episodes drawn from its own seed (so evaluating a run again gives the same
# numbers); tools/summarize_runs.py then tabulates copies of the finished runs' curves and evaluations into
# OUT/summary.md and draws OUT.svg, and each finished run's log, losses and timing are copied into OUT.
# Usage: scripts/summarize_finished.sh RUNS OUT [QUEUE_LOG...] (the queue logs are joined into OUT/queue.log);
# PPRL_BIN=DIR uses the evaluate binary in DIR (default build/release/examples/dart).
set -euo pipefail
cd "$(dirname "$0")/.."
R=${1:?usage: scripts/summarize_finished.sh RUNS OUT [QUEUE_LOG...]}
B=${2:?usage: scripts/summarize_finished.sh RUNS OUT [QUEUE_LOG...]}
shift 2
bin=${PPRL_BIN:-build/release/examples/dart}
[ -x "$bin/evaluate" ] || { echo "no evaluate binary in $bin (set PPRL_BIN)" >&2; exit 2; }
read -r -a geometries <<< "${GEOMETRIES:-held_out train}"
finished() { grep -qs '^final:' "$1/log.txt"; }  # as scripts/learn_dart.sh
mkdir -p "$B"
mapfile -t encoders < <(for d in "$R"/*_s*/; do d=${d%/}; n=$(basename "$d"); echo "${n%_s*}"; done | sort -u)
for enc in "${encoders[@]}"; do
  runs=()
  for d in "$R/${enc}"_s*/; do d=${d%/}; if finished "$d"; then runs+=("$d"); fi; done
  [ ${#runs[@]} -gt 0 ] || continue
  pids=()
  for geo in "${geometries[@]}"; do
    OMP_NUM_THREADS=1 "$bin/evaluate" --geometry "$geo" --episodes "${EVAL_EPISODES:-50}" \
      --csv "$R/${enc}_eval_$geo.csv" "${runs[@]}" > "$R/${enc}_eval_$geo.txt" &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p" || { echo "evaluate of $enc failed (see $R/${enc}_eval_*.txt)" >&2; exit 1; }; done
done
T=$(mktemp -d)
trap 'rm -rf "$T"' EXIT
S=$T/$(basename "$B")   # the summary names the grid after this folder
mkdir -p "$S"
for d in "$R"/*_s*/; do
  d=${d%/}; n=$(basename "$d")
  finished "$d" || continue
  cp "$d/eval.csv" "$S/$n.csv"
  cp "$d/log.txt" "$B/$n-log.txt"; cp "$d/losses.csv" "$B/$n-losses.csv"
  [ ! -f "$d/timing.txt" ] || cp "$d/timing.txt" "$B/$n-timing.txt"
done
cp "$R"/*_eval_* "$S/"
/usr/bin/python3 tools/summarize_runs.py "$S" --metric success --svg "${B%/}.svg" --copy "$B" > "$B/summary.md"
cp "$R"/*_eval_* "$B/"
[ $# -eq 0 ] || cat "$@" > "$B/queue.log"
cat "$R"/*_eval_held_out.txt
