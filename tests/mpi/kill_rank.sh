#!/usr/bin/env bash
# A rank killed in the middle of a run over MPI: the job ends (not a hang), with a message that names the rank and
# the reason, and the last checkpoint (written before the kill) is intact: it resumes at the same world size.
# Usage: kill_rank.sh MPIEXEC "FLAGS;..." TEST_MPI_BINARY
set -u
mpiexec=$1
IFS=';' read -r -a flags <<< "$2"
bin=$3
dir=$(mktemp -d /tmp/pprl_kill_rank.XXXXXX)
trap 'rm -rf "$dir"' EXIT
fail() { echo "kill_rank.sh: FAILED: $*"; exit 1; }

out=$(timeout 300 "$mpiexec" "${flags[@]}" -np 2 "$bin" --train-then-die "$dir/run" 2>&1)
rc=$?
echo "$out" | tail -n 20
[ "$rc" -ne 0 ] || fail "the job with a killed rank exited 0"
[ "$rc" -ne 124 ] || fail "the job with a killed rank did not end (timeout)"
echo "$out" | grep -Eq "rank 1 .*(signal 9|Killed)" || fail "no message names rank 1 and its signal"
[ -f "$dir/run/training_state.safetensors" ] && [ -f "$dir/run/training_state.rank1.safetensors" ] ||
  fail "the checkpoint's files are missing"

out=$(timeout 300 "$mpiexec" "${flags[@]}" -np 2 "$bin" --resume "$dir/run" 2>&1)
rc=$?
echo "$out" | tail -n 5
[ "$rc" -eq 0 ] || fail "the checkpoint written before the kill did not resume (exit $rc)"
echo "$out" | grep -q "resumed at step 120" || fail "the resume did not report its step"
echo "kill_rank.sh: passed"
