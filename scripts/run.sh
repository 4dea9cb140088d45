#!/usr/bin/env bash
# The main job: builds the examples (Release, -march=native; DART from scripts/setup.sh --with-dart) and trains
# SAC with a small PPRL encoder on the DART Reach task (a 4-joint arm moves its fingertip to a target it sees
# only as green points in its point cloud) on a short default budget of 10,000 environment steps (on an AVX-512 CPU
# about six minutes on one core, three on two; about eight on two cores with AVX2 only: each update's batch is cut into 8 shards that run on every core, with the
# same numbers on any number of cores; OMP_NUM_THREADS=1 keeps it to one), then prints the final evaluation: the
# success rate (fingertip within 3 cm) and the mean
# return of 20 deterministic episodes (95 % Wilson and bootstrap intervals), and writes the learning curve (an
# evaluation every 1,000 steps beside the training episodes' returns) to runs/main/curve.svg. Extra arguments go to the program, e.g. --steps 30000 --seed 3, --task push|open_drawer,
# --encoder aux|pointnet, --out DIR, --resume. Run scripts/setup.sh --with-dart first.
set -euo pipefail
cd "$(dirname "$0")/.."
cmake -S . -B build/run -DCMAKE_BUILD_TYPE=Release -DPPRL_BUILD_TESTS=OFF -DPPRL_BUILD_BENCHMARKS=OFF -DPPRL_DART=ON
cmake --build build/run -j"${PPRL_JOBS:-2}" --target train
OMP_NUM_THREADS=${OMP_NUM_THREADS:-$(nproc)} ./build/run/examples/dart/train --task reach --encoder pprl --steps 10000 \
  --eval-every 1000 --out runs/main "$@"
