#!/bin/bash
# train.sh NAME EPOCHS SHARD_SEEDS... : an episode encoder on the pooled shards (keep-best), then its noisy-window rating
cd /work/main
n=$1; e=$2; shift 2
files=(); for s in "$@"; do files+=(runs/eps4/$s.npz); done
OMP_NUM_THREADS=1 .venv/bin/python research/episode_sleep.py --dataset data/intersection4.npz \
  --model inference/checkpoints/intersection4_eb_closed_loop.pt --episodes-from "${files[@]}" --seed 101 \
  --epochs $e --keep-best --out runs/eps4/$n > runs/eps4/$n.log 2>&1 || exit 1
OMP_NUM_THREADS=1 .venv/bin/python research/calibration_noisy_windows.py --dataset data/intersection4.npz \
  --models runs/eps4/$n/episode_encoder.pt --windows 300 --out runs/eps4/$n/calibration_noisy_windows.json > runs/eps4/$n.cal.log 2>&1
