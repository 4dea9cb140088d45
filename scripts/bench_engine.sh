#!/usr/bin/env bash
# The engine's figures of bench/RESULTS.md ("The engine on this CPU"), pprl and the PyTorch peers in one
# session, one core unless said otherwise: the peaks, Linear(512->512) and a transformer block (d 384) in FP32 and
# bf16 on each GEMM backend, the block's GEMMs alone (the non-GEMM share), 1 and 2 threads, the encoder's batch-1
# forward and batch-128 forward+backward, and the PPRL+Aux step. Writes everything to $OUT (default
# bench/results/engine-<cpu>), one file per program.
# Usage: scripts/bench_engine.sh [BUILD_DIR]   (a Release build with -DPPRL_WITH_ONEDNN=ON for the oneDNN rows;
#        the PyTorch peers need scripts/setup.sh --with-torch; PPRL_BENCH_SKIP_TORCH=1 skips them,
#        PPRL_BENCH_SKIP_PPRL=1 runs only them)
set -euo pipefail
cd "$(dirname "$0")/.."
build=${1:-build/release}
cpu=$(lscpu | sed -n 's/^Model name: *//p' | head -1 | tr -c 'A-Za-z0-9\n' '-' | sed 's/--*/-/g; s/-$//')
out=${OUT:-bench/results/engine-$cpu}
mkdir -p "$out"
cmake --build "$build" -j"${PPRL_JOBS:-2}" --target bench_peak bench_nn bench_encoder
lscpu > "$out/lscpu.txt"
echo "== $(sed -n 's/^Model name: *//p' "$out/lscpu.txt" | head -1) -> $out"

if [ "${PPRL_BENCH_SKIP_PPRL:-0}" != 1 ]; then
  echo "== peaks"
  "$build/bench/bench_peak" --benchmark_repetitions=3 --benchmark_report_aggregates_only=true | tee "$out/bench_peak.txt"
  echo "== Linear and block (B 128), every backend and precision"
  "$build/bench/bench_nn" --benchmark_filter='B:128|linear' --benchmark_repetitions=3 \
    --benchmark_report_aggregates_only=true | tee "$out/bench_nn.txt"
  echo "== encoder batch 1, encoder fwd+bwd batch 128, PPRL+Aux step batch 128"
  "$build/bench/bench_encoder" --benchmark_filter='encoder_forward_batch1|encoder_forward_backward/B:128|aux_forward_backward/B:128/threads:1' \
    --benchmark_repetitions=2 --benchmark_report_aggregates_only=true | tee "$out/bench_encoder.txt"
fi

if [ "${PPRL_BENCH_SKIP_TORCH:-0}" != 1 ]; then
  # The peers on one thread: PyTorch's pool, OpenMP's and OpenBLAS's own (torch.set_num_threads alone leaves
  # OpenBLAS on every core); each peer also checks the counts it runs with and prints them (bench/torch_threads.py).
  # PyTorch's fastest FP32 setting on a CPU with AVX512-BF16 (Zen 4/5, Cooper Lake, Sapphire Rapids) is OpenBLAS's
  # Cooper Lake kernels: set for these commands alone, with a preset OPENBLAS_L2_SIZE dropped with it (the machine
  # may preset both for its own reasons; they stay as they are for everything else).
  torch_env=(OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1)
  if grep -qw avx512_bf16 /proc/cpuinfo; then torch_env=(-u OPENBLAS_L2_SIZE "${torch_env[@]}" OPENBLAS_CORETYPE=Cooperlake); fi
  for prec in "" --bf16; do
    tag=${prec:+-bf16}
    echo "== PyTorch peers ${prec:-fp32} (env ${torch_env[*]})"
    env "${torch_env[@]}" /usr/bin/python3 bench/torch_nn.py --threads 1 $prec | tee "$out/torch_nn$tag.txt"
    env "${torch_env[@]}" /usr/bin/python3 bench/torch_encoder.py --threads 1 --batches 128 $prec | tee "$out/torch_encoder$tag.txt"
    env "${torch_env[@]}" /usr/bin/python3 bench/torch_aux.py --threads 1 --reps 2 $prec | tee "$out/torch_aux$tag.txt"
  done
fi
echo "== done: $out"
