#!/usr/bin/env bash
# SAC updates over MPI ranks on this machine (bench_mpi, one thread per rank): for each agent, 1 rank and 2 ranks
# at the same per-rank batch (the global batch doubles), and 2 ranks at the same global batch (each rank half);
# the agent's 8 shards are divided among the ranks (the same numbers as one process with 8 shards at the same
# global batch). Output: OUT (default bench/results/mpi-AMD-EPYC) with lscpu and one file per agent.
# Usage: scripts/bench_mpi.sh [BUILD_DIR]   (built with -DPPRL_WITH_MPI=ON; OUT=... to choose the folder)
set -euo pipefail
build=${1:-build/release}
out=${OUT:-bench/results/mpi-$(lscpu | sed -n 's/^Model name: *//p' | head -1 | tr -c 'A-Za-z0-9\n' '-' | cut -c1-20 | sed 's/-*$//')}
mkdir -p "$out"
lscpu > "$out/lscpu.txt"
bin=$build/examples/bench_mpi
mpirun=(mpirun --oversubscribe --bind-to none)
[ "$(id -u)" = 0 ] && mpirun+=(--allow-run-as-root)
export OMP_NUM_THREADS=1
run() {  # agent share ranks updates repeats
  echo "\$ OMP_NUM_THREADS=1 ${mpirun[*]} -np $3 $bin --agent $1 --share $2 --updates $4 --repeats $5 ${EXTRA:-}"
  "${mpirun[@]}" -np "$3" "$bin" --agent "$1" --share "$2" --updates "$4" --repeats "$5" ${EXTRA:-}
}
for agent in pprl aux pointnet; do
  {
    run $agent 128 1 10 5
    run $agent 128 2 10 5
    run $agent 64 2 10 5
  } 2>&1 | tee "$out/$agent.txt"
done
{
  run paper-pprl 32 1 2 3
  run paper-pprl 32 2 2 3
  run paper-pprl 16 2 2 3
} 2>&1 | tee "$out/paper-pprl.txt"
