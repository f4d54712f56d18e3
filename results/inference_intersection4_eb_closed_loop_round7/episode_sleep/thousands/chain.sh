#!/bin/bash
# one core's chain of 1250-episode shards of the round-7 model's own episodes
cd /work/main
for s in "$@"; do
  [ -f runs/eps4/s$s.npz ] && continue
  OMP_NUM_THREADS=1 .venv/bin/python research/episode_sleep.py --dataset data/intersection4.npz \
    --model inference/checkpoints/intersection4_eb_closed_loop.pt --episodes 1250 --seed $s \
    --save-episodes runs/eps4/s$s.npz --simulate-only --out runs/eps4 > runs/eps4/s$s.log 2>&1
done
