#!/usr/bin/env bash
# A short smoke run of each DART task (no learning claim): a few hundred steps with updates, a checkpoint, a
# resume, evaluate on the held-out geometries and look. Usage: scripts/smoke_dart.sh BUILD_DIR.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${1:?usage: scripts/smoke_dart.sh BUILD_DIR}/examples/dart
out=build/smoke
rm -rf "$out"
mkdir -p "$out"
for task in reach push open_drawer; do
  echo "-- $task"
  OMP_NUM_THREADS=1 "$bin/train" --task "$task" --steps 240 --warmup 120 --eval-every 0 --eval-episodes 2 \
    --camera 24 --checkpoint-every 120 --out "$out/$task" --quiet
  test -s "$out/$task/policy.safetensors" && test -s "$out/$task/training_state.safetensors" && test -s "$out/$task/curve.svg"
  OMP_NUM_THREADS=1 "$bin/evaluate" --geometry held_out --episodes 2 --csv "$out/$task/evaluation.csv" "$out/$task"
  test "$(wc -l < "$out/$task/evaluation.csv")" = 2
  OMP_NUM_THREADS=1 "$bin/evaluate" --policy random --task "$task" --runs 2 --episodes 2 --camera 24 \
    | tee "$out/$task/random.txt"
  grep -q "2 runs x 2 stochastic episodes (4 distinct start states)" "$out/$task/random.txt"
  "$bin/look" --task "$task" --steps 3 --camera 24 --out "$out/$task/look"
  test -s "$out/$task/look_obs.ply" && test -s "$out/$task/look_obs.png"
done
echo "-- demonstrations: the scripted solver acts the first steps; fingertip-velocity control"
OMP_NUM_THREADS=1 "$bin/train" --task push --control tip --steps 150 --warmup 100 --demos 120 --demo-noise 0.1 \
  --demo-share 0.5 --eval-every 0 --eval-episodes 1 --camera 24 --out "$out/push-demos" --quiet | tee "$out/demos.log"
grep -q "(tip_velocity control)" "$out/demos.log"
grep -q "120 solver steps (noise 0.1, share 0.5)" "$out/demos.log"
grep -q "^final: 150 steps, 25 updates" "$out/demos.log"
OMP_NUM_THREADS=1 "$bin/evaluate" --geometry held_out --episodes 1 "$out/push-demos" | tee "$out/demos-eval.txt"
grep -q "^push (tip_velocity control), held-out geometries" "$out/demos-eval.txt"  # the control from the metadata
echo "-- joint position targets, with demonstrations"
OMP_NUM_THREADS=1 "$bin/train" --task reach --control position --steps 150 --warmup 100 --demos 60 \
  --eval-every 0 --eval-episodes 1 --camera 24 --out "$out/reach-position" --quiet | tee "$out/position.log"
grep -q "(joint_position control)" "$out/position.log"
OMP_NUM_THREADS=1 "$bin/evaluate" --geometry held_out --episodes 1 "$out/reach-position" | tee "$out/position-eval.txt"
grep -q "^reach (joint_position control), held-out geometries" "$out/position-eval.txt"
echo "-- resume"
OMP_NUM_THREADS=1 "$bin/train" --task reach --steps 300 --warmup 120 --eval-every 0 --eval-episodes 2 --camera 24 \
  --out "$out/reach" --resume --quiet | tee "$out/resume.log"
grep -q "resumed from" "$out/resume.log"
grep -q "^final: 300 steps, .* over its pieces (this one: " "$out/resume.log"  # the seconds of all pieces, and this one's
echo "-- learn_dart.sh in pieces: a stopped run resumes from its checkpoint, two queues share the folder"
grid=$out/grid
mkdir -p "$grid/pointnet_s0"
# a piece stopped after its checkpoint at step 120: its log has no final line
OMP_NUM_THREADS=1 "$bin/train" --task reach --encoder pointnet --seed 0 --steps 120 --warmup 60 --eval-every 60 \
  --eval-episodes 1 --camera 24 --checkpoint-every 60 --out "$grid/pointnet_s0" --quiet > "$grid/pointnet_s0/log.txt"
sed -i '/^final:/d' "$grid/pointnet_s0/log.txt"
queue() {
  RUNS=$grid SEEDS="0 1" STEPS=240 EVAL_EVERY=60 CURVE_EPISODES=1 EVAL_EPISODES=1 PPRL_BIN=$bin PPRL_PARALLEL=1 \
    TRAIN_ARGS="--warmup 60 --camera 24 --checkpoint-every 60" bash scripts/learn_dart.sh reach pointnet
}
queue > "$out/queue1.log" 2>&1 &
queue > "$out/queue2.log" 2>&1
wait $!
cat "$out/queue1.log" "$out/queue2.log"
grep -q "pointnet_s0: resumed" "$out/queue1.log" "$out/queue2.log"
grep -q "^resumed from .* at 120 steps" "$grid/pointnet_s0/log.txt"
for s in 0 1; do grep -q "^final: 240 steps" "$grid/pointnet_s$s/log.txt"; done
# each evaluation step once in the resumed run's log, and both runs evaluated by the queue that finished last
test "$(cut -d, -f1 "$grid/pointnet_s0/eval.csv" | tail -n +2 | tr '\n' ' ')" = "60 120 180 240 "
test "$(wc -l < "$grid/pointnet_eval_held_out.csv")" = 3
echo "-- summarize_finished.sh: the finished runs' records outlive the runs folder"
rec=$out/grid-record
EVAL_EPISODES=1 GEOMETRIES=held_out PPRL_BIN=$bin bash scripts/summarize_finished.sh "$grid" "$rec" \
  "$out/queue1.log" > "$out/record1.txt"
test -s "$rec/pointnet_s0/policy.safetensors" && test -s "$rec/pointnet_s1-log.txt" && test -s "$rec/queue1.log"
# evaluated one by one, the runs give what learn_dart.sh's evaluation of them together gave (the run's path aside)
cut -d, -f2- "$grid/pointnet_eval_held_out.csv" > "$out/together.csv"
cut -d, -f2- "$rec/pointnet_eval_held_out.csv" > "$out/one-by-one.csv"
cmp "$out/together.csv" "$out/one-by-one.csv"
# a later machine: seed 0 is gone with its folder, seed 1's policy was not kept; seed 2 is new
rm -rf "$grid/pointnet_s0" "$grid/pointnet_s1" "$rec/pointnet_s1/policy.safetensors"
mkdir -p "$grid/pointnet_s2"
OMP_NUM_THREADS=1 "$bin/train" --task reach --encoder pointnet --seed 2 --steps 120 --warmup 60 --eval-every 60 \
  --eval-episodes 1 --camera 24 --out "$grid/pointnet_s2" --quiet > "$grid/pointnet_s2/log.txt"
EVAL_EPISODES=1 GEOMETRIES=held_out PPRL_BIN=$bin bash scripts/summarize_finished.sh "$grid" "$rec" > "$out/record2.txt"
test "$(wc -l < "$rec/pointnet_eval_held_out.csv")" = 4
head -n 3 "$rec/pointnet_eval_held_out.csv" | cut -d, -f2- | cmp - "$out/together.csv"
if EVAL_EPISODES=1 GEOMETRIES=train PPRL_BIN=$bin bash scripts/summarize_finished.sh "$grid" "$rec" \
  > "$out/record3.txt" 2>&1; then exit 1; fi
grep -q "pointnet_s1 has neither a policy nor an evaluation on train" "$out/record3.txt"
echo "-- bad values name their option"
for prog in train evaluate look; do
  if "$bin/$prog" --camera x > "$out/bad.txt" 2>&1; then exit 1; fi
  grep -q -- "--camera" "$out/bad.txt" || { cat "$out/bad.txt"; exit 1; }
done
if "$bin/train" --steps -5 > "$out/bad.txt" 2>&1; then exit 1; fi
grep -q -- "--steps" "$out/bad.txt" || { cat "$out/bad.txt"; exit 1; }
