#!/usr/bin/env bash
# The main job: builds the examples (Release, -march=native) and runs the observation-pipeline demo on a short
# default budget. Extra arguments go to the demo (e.g. --batch 64 --seed 3). Run scripts/setup.sh first.
set -euo pipefail
cd "$(dirname "$0")/.."
cmake -S . -B build/run -DCMAKE_BUILD_TYPE=Release -DPPRL_BUILD_TESTS=OFF -DPPRL_BUILD_BENCHMARKS=OFF
cmake --build build/run -j"${PPRL_JOBS:-2}" --target patch_demo
./build/run/examples/patch_demo "$@"
