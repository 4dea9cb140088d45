#!/usr/bin/env bash
# Builds the libFuzzer targets in tests/fuzz/ with clang++ (-fsanitize=fuzzer,address,undefined) into build/fuzz
# and runs each for a bounded time on a working copy of its seed corpus (tests/fuzz/corpus/<target>/ is only
# read). Exits non-zero when a target crashes, trips a sanitizer, leaks, times out or throws anything that is
# not a pprl::Error; the input that did it is kept in build/fuzz/artifacts/<target>/. Inputs are at most 4096
# bytes, or the number in tests/fuzz/<target>.max_len for targets whose inputs are larger (a training state).
#   PPRL_FUZZ_SECONDS   seconds per target (default 60; 0 runs only the seed corpus once)
#   PPRL_FUZZ_TARGETS   targets to build and run (default: every tests/fuzz/fuzz_*.cpp)
#   CXX                 the compiler (default clang++; libFuzzer comes with Debian's libclang-rt-14-dev)
# Reproduce a finding: build/fuzz/<target> build/fuzz/artifacts/<target>/crash-...
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${PPRL_FUZZ_SECONDS:-60}
cxx=${CXX:-clang++}
out=build/fuzz
targets=${PPRL_FUZZ_TARGETS:-$(cd tests/fuzz && ls fuzz_*.cpp | sed 's/\.cpp$//')}
flags=(-std=c++20 -O1 -g -fno-omit-frame-pointer -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all
       -Wall -Wextra -Iinclude -isystem /usr/include/eigen3)
mkdir -p "$out"

# the targets compile side by side, PPRL_JOBS at a time (default 2)
jobs=${PPRL_JOBS:-2}
pids=()
build_failed=0
for t in $targets; do
  echo "== fuzz: building $t"
  "$cxx" "${flags[@]}" "tests/fuzz/$t.cpp" -o "$out/$t" &
  pids+=($!)
  if [ "${#pids[@]}" -ge "$jobs" ]; then
    wait "${pids[0]}" || build_failed=1
    pids=("${pids[@]:1}")
  fi
done
for p in "${pids[@]}"; do wait "$p" || build_failed=1; done
if [ "$build_failed" != 0 ]; then
  echo "== fuzz: a target did not compile (see above)"
  exit 1
fi

failed=()
for t in $targets; do
  work="$out/corpus/$t"
  artifacts="$out/artifacts/$t"
  rm -rf "$work" "$artifacts"
  mkdir -p "$work" "$artifacts"
  if [ -d tests/fuzz/corpus/"$t" ]; then cp tests/fuzz/corpus/"$t"/* "$work"/; fi
  log="$out/$t.log"
  if [ "$seconds" = 0 ]; then
    echo "== fuzz: $t on its $(ls "$work" | wc -l) seeds"
    run=("$out/$t" -runs=0 "$work")
  else
    max_len=4096
    if [ -f tests/fuzz/"$t".max_len ]; then max_len=$(tr -d '[:space:]' < tests/fuzz/"$t".max_len); fi
    echo "== fuzz: $t for ${seconds}s on $(ls "$work" | wc -l) seeds, inputs up to $max_len bytes (log: $log)"
    run=("$out/$t" -max_total_time="$seconds" -timeout=10 -rss_limit_mb=2048 -max_len="$max_len"
         -print_final_stats=1 "$work")
  fi
  set +e
  ASAN_OPTIONS=detect_leaks=1:abort_on_error=1 UBSAN_OPTIONS=print_stacktrace=1 \
    "${run[@]}" -artifact_prefix="$artifacts/" >"$log" 2>&1
  rc=$?
  set -e
  grep -E "stat::number_of_executed_units|stat::new_units_added|Done [0-9]+ runs|INFO: seed corpus" "$log" || true
  if [ "$rc" != 0 ]; then
    echo "== fuzz: $t FAILED (exit $rc); the end of $log:"
    tail -n 40 "$log"
    ls "$artifacts"
    failed+=("$t")
  else
    echo "== fuzz: $t passed ($(ls "$work" | wc -l) corpus files after the run)"
  fi
done
if [ "${#failed[@]}" -ne 0 ]; then
  echo "== fuzz: failures in ${failed[*]}"
  exit 1
fi
echo "== fuzz: all targets passed"
