#!/usr/bin/env bash
# Builds and runs the whole test suite: the Release build (tests, benchmarks and examples compile, the DART
# examples included; CTest runs the tests, the camera and task tests among them), a smoke run of each DART
# task, the tests of the hand-indexed code under AddressSanitizer + UndefinedBehaviorSanitizer, a downstream project built against
# the installed package, and the libFuzzer targets for a bounded time (scripts/fuzz.sh). Run
# scripts/setup.sh --with-dart first.
set -euo pipefail
cd "$(dirname "$0")/.."
jobs=${PPRL_JOBS:-2}

echo "== Release build and tests"
cmake -S . -B build/release -DCMAKE_BUILD_TYPE=Release -DPPRL_DART=ON -DPPRL_WITH_ONEDNN=ON -DPPRL_WITH_MPI=ON
cmake --build build/release -j"$jobs"
ctest --test-dir build/release --output-on-failure -j"$jobs"

echo "== DART examples: a short smoke run of each task, resume, evaluate, look"
bash scripts/smoke_dart.sh build/release

echo "== AddressSanitizer + UndefinedBehaviorSanitizer"
# The tests of the code that indexes memory by hand: the kernels (FPS, kNN, attention, the aux kernels, GEMM and
# its packing), clouds and batches, preprocessing, safetensors and checkpoints' tensors (io), the replay buffer,
# evaluation, and the whole PPRL and PPRL+Aux encoders forward and backward over ragged batches (encoder, aux).
# Left to the Release run above: the PyTorch-fixture tests and the bf16 and finite-difference layer tests (the same
# passes as encoder and aux, compared by value), test_alloc (it counts nothing under the sanitizer), and the SAC
# and trainer tests (their files' parsing is fuzzed below under the same sanitizers). Sanitizing every test would take
# about 40 minutes on 2 cores of an AVX2 EPYC (from its objects' times), these take 7.5: PPRL_SANITIZE_TESTS=all
# sanitizes every one.
# -O1 -g1: the sanitizers' usual level (a third less compile time than -O2) and line tables (a report still names
# file and line). The finite-difference checks look at 2 entries per parameter there (tests/nn_testing.hpp).
sanitize_tests="test_core;test_batch;test_fps;test_knn;test_aux_kernels;test_attention_kernels;test_gemm;test_preprocess"
sanitize_tests+=";test_io;test_replay;test_evaluation;test_encoder;test_aux"
if [ "${PPRL_SANITIZE_TESTS:-}" = all ]; then sanitize_tests=""; fi
cmake -S . -B build/asan -DCMAKE_BUILD_TYPE=RelWithDebInfo -DCMAKE_CXX_FLAGS_RELWITHDEBINFO="-O1 -g1 -DNDEBUG" \
  -DPPRL_SANITIZE="address;undefined" -DPPRL_BUILD_BENCHMARKS=OFF -DPPRL_BUILD_EXAMPLES=OFF -DPPRL_OPENMP=OFF \
  -DPPRL_TESTS="$sanitize_tests"
cmake --build build/asan -j"$jobs"
ASAN_OPTIONS=detect_leaks=1 UBSAN_OPTIONS=print_stacktrace=1 ctest --test-dir build/asan --output-on-failure -j"$jobs"

echo "== install + downstream find_package(pprl)"
rm -rf build/prefix build/consumer
cmake --install build/release --prefix build/prefix
cmake -S tests/consumer -B build/consumer -DCMAKE_PREFIX_PATH="$PWD/build/prefix" -DCMAKE_BUILD_TYPE=Release
cmake --build build/consumer -j"$jobs"
./build/consumer/pprl_consumer

# 30 s per target here (fuzz.sh alone defaults to 60): the whole command stays well inside CI's 45 minutes
echo "== libFuzzer (safetensors reader, cloud batch validation; PPRL_FUZZ_SECONDS per target, default 30 here)"
PPRL_FUZZ_SECONDS=${PPRL_FUZZ_SECONDS:-30} bash scripts/fuzz.sh
echo "== all test stages passed"
