#!/bin/bash
# wait for pid $1, then 1250-episode shards of the TRUE prior (diagnosis) under the given seeds
cd /work/main
w=$1; shift
while kill -0 $w 2>/dev/null; do sleep 10; done
for s in "$@"; do
  [ -f runs/eps4/t$s.npz ] && continue
  OMP_NUM_THREADS=1 .venv/bin/python research/episode_sleep.py --dataset data/intersection4.npz \
    --model inference/checkpoints/intersection4_eb_closed_loop.pt --episodes 1250 --seed $s --true-prior \
    --save-episodes runs/eps4/t$s.npz --simulate-only --out runs/eps4 > runs/eps4/t$s.log 2>&1
done
