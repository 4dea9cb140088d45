#!/usr/bin/env bash
# The main job: builds the examples (Release, -march=native) and trains SAC with a small PPRL encoder on the
# point-cloud pendulum (the pendulum seen only as a 3-D point cloud plus its angular velocity) on a short default
# budget of 10,000 environment steps (a few minutes on one core), then prints the final evaluation: the mean
# return of 10 deterministic episodes with its 95 % bootstrap confidence interval (a random policy scores about
# -1,200, a good one -100 to -200). Extra arguments go to the program, e.g. --steps 20000 --seed 3,
# --encoder aux|pprl-ref|pointnet|state, --out DIR, --resume. Run scripts/setup.sh first.
set -euo pipefail
cd "$(dirname "$0")/.."
cmake -S . -B build/run -DCMAKE_BUILD_TYPE=Release -DPPRL_BUILD_TESTS=OFF -DPPRL_BUILD_BENCHMARKS=OFF
cmake --build build/run -j"${PPRL_JOBS:-2}" --target train_pendulum
OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} ./build/run/examples/train_pendulum --encoder pprl --steps 10000 --out runs/main "$@"
