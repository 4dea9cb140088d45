#!/bin/bash
# The paper-size SAC updates on 1 and 2 threads, FP32 and bf16, batch whole and 8 shards (issue #20); run from the
# repository root after building build/release.
d=bench/results/paper-threads-zen5
for agent in PPRL PPRLAux; do
  for gemm in 0 1; do
    for shards in 1 8; do
      scripts/bench_pairs.sh "SacUpdate_${agent}/B:128/shards:${shards}/gemm:${gemm}" 3 $d/pairs-${agent}-shards${shards}-gemm${gemm}.txt
    done
  done
done
