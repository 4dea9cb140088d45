#!/usr/bin/env bash
# OpenDrawer seeds 3 and 4, the same train command as scripts/learn_dart.sh, once the Push queue's training is done
cd /work/main
until grep -q "^== evaluation" runs/tipdemos30k-queue.log; do sleep 20; done
echo "start $(date +%T)"
printf '%s\n' aux:3 pprl:3 pointnet:3 aux:4 pprl:4 pointnet:4 | xargs -P 2 -I{} bash -c '
  j={}; enc=${j%%:*}; seed=${j##*:}; out=runs/open_drawer/${enc}_s${seed}
  if [ -f "$out/log.txt" ] && grep -q "^final:" "$out/log.txt"; then echo "== $out: done"; exit 0; fi
  rm -rf "$out"; mkdir -p "$out"; echo "== $out: started $(date +%T)"
  OMP_NUM_THREADS=1 build/release/examples/dart/train --task open_drawer --encoder $enc --seed $seed --steps 15000 --out $out \
    --eval-every 1000 --eval-episodes 10 --quiet > $out/log.txt 2>&1 || { echo "== $out: FAILED"; exit 1; }
  echo "== $out: $(grep "^final:" $out/log.txt)"'
echo "end $(date +%T)"
