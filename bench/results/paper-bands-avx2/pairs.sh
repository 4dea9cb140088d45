#!/bin/bash
# Interleaved 1-thread / 2-thread runs of one bench_rl row (A B A B ...), so that the machine's drift hits both.
# usage: pairs.sh FILTER PAIRS OUTFILE [env assignments...]
filter=$1; pairs=$2; out=$3; shift 3
: > "$out"
for p in $(seq 1 "$pairs"); do
  for t in 1 2; do
    line=$(env "$@" OMP_NUM_THREADS=$t build/release/bench/bench_rl --benchmark_filter="$filter" 2>&1 | grep '^BM_')
    echo "pair $p threads $t $line" | tee -a "$out"
  done
done
