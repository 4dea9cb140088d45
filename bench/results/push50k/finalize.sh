#!/usr/bin/env bash
# evaluate the finished runs of runs/push50k (those the queue has not evaluated), summarize, copy to bench/results
set -euo pipefail
cd /work/main
R=runs/push50k B=bench/results/push50k
for enc in aux pprl pointnet; do
  runs=()
  for s in 0 1 2 3 4; do if grep -q "^final:" $R/${enc}_s$s/log.txt 2>/dev/null; then runs+=($R/${enc}_s$s); fi; done
  for geo in held_out train; do
    OMP_NUM_THREADS=1 runs/bin-00d2e32/evaluate --geometry $geo --episodes 50 --csv $R/${enc}_eval_$geo.csv "${runs[@]}" \
      > $R/${enc}_eval_$geo.txt &
  done
  wait
done
T=/tmp/fin/push50k; rm -rf /tmp/fin; mkdir -p $T   # only the finished runs, so a run in progress stays out
for d in $R/*_s?; do if grep -q "^final:" $d/log.txt; then cp $d/eval.csv $T/$(basename $d).csv; fi; done
cp $R/*_eval_* $T/
/usr/bin/python3 tools/summarize_runs.py $T --metric success --svg bench/results/push50k.svg --copy $B > $B/summary.md
for d in $R/*_s?; do
  n=$(basename $d)
  if ! grep -q "^final:" $d/log.txt; then continue; fi
  cp $d/log.txt $B/$n-log.txt; cp $d/losses.csv $B/$n-losses.csv; cp $d/timing.txt $B/$n-timing.txt
done
cp $R/*_eval_* $B/
cat runs/push50k-q1.log runs/push50k-q2b.log runs/push50k-q3.log runs/push50k-q4.log runs/push50k-q5.log runs/push50k-q6.log > $B/queue.log
cat $R/*_eval_held_out.txt
