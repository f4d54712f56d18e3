#!/bin/bash
# The shipped 4-player model's sleep simulations: one worker per core, run from the repository
# root, e.g. `sleep_shards.sh 1 2 5 &` and `sleep_shards.sh 3 4 6 &` (16.6-18.7 min per shard of
# 12,500 on one thread, two at a time); runs/eb4_r6/r6_tied.pt is made from the round-6 candidates
# (README, "An empirical-Bayes prior").
for s in "$@"; do
  OMP_NUM_THREADS=1 .venv/bin/python -m bayes_inverse.inference.training.forward_kl --model runs/eb4_r6/r6_tied.pt \
    --dataset data/intersection4.npz --simulations 12500 --solve-batch 2048 --seed "$s" --threads 1 \
    --save-simulations "runs/eb4_r6_sleep/sims_s$s.npz" --simulate-only
done
