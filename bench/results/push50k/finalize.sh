#!/usr/bin/env bash
# while runs of runs/push50k are still going: evaluate every finished run (a run's episodes come from its own
# seed, so an evaluated run gives the same numbers again), summarize only the finished runs, copy to bench/results
set -euo pipefail
cd /work/main
R=runs/push50k B=bench/results/push50k
finished() { grep -qs '^final:' "$1/log.txt"; }  # as scripts/learn_dart.sh
for enc in aux pprl pointnet; do
  runs=()
  for s in 0 1 2 3 4; do if finished $R/${enc}_s$s; then runs+=($R/${enc}_s$s); fi; done
  for geo in held_out train; do
    OMP_NUM_THREADS=1 runs/bin-00d2e32/evaluate --geometry $geo --episodes 50 --csv $R/${enc}_eval_$geo.csv "${runs[@]}" \
      > $R/${enc}_eval_$geo.txt &
  done
  wait
done
T=/tmp/fin/push50k; rm -rf /tmp/fin; mkdir -p $T   # only the finished runs, so a run in progress stays out
for d in $R/*_s?; do if finished $d; then cp $d/eval.csv $T/$(basename $d).csv; fi; done
cp $R/*_eval_* $T/
/usr/bin/python3 tools/summarize_runs.py $T --metric success --svg bench/results/push50k.svg --copy $B > $B/summary.md
for d in $R/*_s?; do
  n=$(basename $d)
  if ! finished $d; then continue; fi
  cp $d/log.txt $B/$n-log.txt; cp $d/losses.csv $B/$n-losses.csv; cp $d/timing.txt $B/$n-timing.txt
done
cp $R/*_eval_* $B/
cat runs/push50k-q1.log runs/push50k-q2b.log runs/push50k-q3.log runs/push50k-q4.log runs/push50k-q5.log runs/push50k-q6.log > $B/queue.log
cat $R/*_eval_held_out.txt
