#!/bin/bash
# Interleaved 1-thread / 2-thread runs of one bench_rl row (A B A B ...), so that the machine's drift hits both.
# usage: scripts/bench_pairs.sh FILTER PAIRS OUTFILE [env assignments...]   (from the repository root, after
# building build/release; FILTER must select exactly one row, e.g. 'SacUpdate_PPRL/B:128/shards:1/gemm:0')
set -euo pipefail
filter=$1; pairs=$2; out=$3; shift 3
bench=build/release/bench/bench_rl
rows=$("$bench" --benchmark_list_tests --benchmark_filter="$filter" | wc -l)
if [ "$rows" != 1 ]; then
  echo "bench_pairs.sh: the filter '$filter' selects $rows rows of bench_rl, not one" >&2
  exit 2
fi
: > "$out"
for p in $(seq 1 "$pairs"); do
  for t in 1 2; do
    line=$(env "$@" OMP_NUM_THREADS=$t "$bench" --benchmark_filter="$filter" 2>&1 | grep '^BM_')
    echo "pair $p threads $t $line" | tee -a "$out"
  done
done
