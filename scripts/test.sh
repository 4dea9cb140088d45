#!/usr/bin/env bash
# Builds and runs the whole test suite: the Release build (tests, benchmarks and examples compile, the DART
# examples included; CTest runs the tests, the camera and task tests among them), a smoke run of each DART
# task, the same tests under AddressSanitizer + UndefinedBehaviorSanitizer, a downstream project built against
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
# -g1: line tables only (a sanitizer report still names file and line): a third less compile time and 40 % less
# compiler memory than -g on the heaviest tests (test_encoder.cpp: 131 against 196 s, 2.6 against 4.4 GB)
cmake -S . -B build/asan -DCMAKE_BUILD_TYPE=RelWithDebInfo -DCMAKE_CXX_FLAGS_RELWITHDEBINFO="-O2 -g1 -DNDEBUG" \
  -DPPRL_SANITIZE="address;undefined" -DPPRL_BUILD_BENCHMARKS=OFF -DPPRL_BUILD_EXAMPLES=OFF -DPPRL_OPENMP=OFF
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
