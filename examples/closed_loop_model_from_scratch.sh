#!/bin/bash
# A closed-loop empirical-Bayes model of a 2-player scenario from nothing but its dataset: no
# earlier model, no open-loop chain. Two worker processes (one per core) run each stage.
#
#   examples/closed_loop_model_from_scratch.sh data/intersection.npz runs/cl_scratch
#
# 1. Round 0: `START_EPISODES` training episodes per shard, candidates from the box's uniform
#    distribution in adapted stages (`--adapt-stages`); the shards pooled by EM. This prior only
#    starts round 1 and its proposals: from the box a few candidates per episode carry its weight
#    (median ESS about 4 of 60), which widens the modes EM fits to them.
# 2. A quick sleep encoder of that prior (`PROPOSAL_SIMULATIONS` simulations).
# 3. Round 1: every training episode, proposed by that encoder's posteriors; the final prior is
#    EM on these candidates alone.
# 4. The model's sleep encoder: `SIMULATIONS` window simulations made in two shards (start states
#    of random training windows). With SLEEP_EPISODES=N > 0 it trains instead on the windows of N
#    closed-loop episodes simulated from the prior (`forward_kl --sleep-episodes`: each window's
#    start state the one its own episode reached, as in the data); on the 2-player intersection that
#    calibrated no better (BENCHMARKS, "Whose miscalibration is it?").
# Run it from the repository root. Each stage's wall time goes to OUT/timings.txt; the model is
# OUT/model.pt (load it with `inference.checkpoints.load_model`). Settings by environment
# variables: START_EPISODES (round 0, per shard), CANDIDATES, COMPONENTS, POSTERIOR_COMPONENTS,
# VARIANCE, PROPOSAL_SIMULATIONS, SLEEP_EPISODES, SIMULATIONS, SEED, and ENCODER_FLAGS (e.g.
# --encoder-context).
set -euo pipefail
DATASET=${1:?usage: $0 DATASET OUT}
OUT=${2:?usage: $0 DATASET OUT}
START_EPISODES=${START_EPISODES:-70}
CANDIDATES=${CANDIDATES:-60}
COMPONENTS=${COMPONENTS:-2}
POSTERIOR_COMPONENTS=${POSTERIOR_COMPONENTS:-2}
VARIANCE=${VARIANCE:-0.1}
PROPOSAL_SIMULATIONS=${PROPOSAL_SIMULATIONS:-3000}
SLEEP_EPISODES=${SLEEP_EPISODES:-0}
SIMULATIONS=${SIMULATIONS:-20000}
SEED=${SEED:-0}
ENCODER_FLAGS=${ENCODER_FLAGS:-}
PY=${PY:-.venv/bin/python}
export OMP_NUM_THREADS=1
mkdir -p "$OUT"
source "$(dirname "$0")/workers.sh"
TRAIN=$(training_episodes "$DATASET")
EPISODES=$(( (TRAIN + 1) / 2 ))  # round 1: every training episode, half in each shard
FIT="$PY -m bayes_inverse.inference.empirical_prior --dataset $DATASET --components $COMPONENTS
     --likelihood-variance $VARIANCE --prediction closed_loop --episode-windows 5 --noisy-windows
     --candidates $CANDIDATES --rounds 1 --widen 3 --proposal-widen 2.0 --seed $SEED --threads 1"
KL="$PY -m bayes_inverse.inference.forward_kl --dataset $DATASET --threads 1 --quiet"
sleep_encoder() {  # PRIOR SIMULATIONS FIRST_SEED SIMS_NAME RUN: simulations in two shards, then the encoder in OUT/RUN
  local prior=$1 half=$(( $2 / 2 )) seed=$3 sims=$4 run=$5 i
  for i in 0 1; do
    $KL --model "$prior" --simulations $half --seed $((seed + i)) \
      --save-simulations "$OUT/${sims}_s$i.npz" --simulate-only > "$OUT/${sims}_s$i.log" 2>&1 &
  done
  wait_all
  $KL --model "$prior" --from-simulations "$OUT/${sims}_s0.npz" "$OUT/${sims}_s1.npz" \
    --posterior-components $POSTERIOR_COMPONENTS $ENCODER_FLAGS --out "$OUT/$run" > "$OUT/$run.log" 2>&1
}

for i in 0 1; do
  $FIT --shard $i 2 --windows $START_EPISODES --adapt-stages 3 --save-candidates "$OUT/round0_s$i" --out "$OUT/round0_s$i/prior.pt" \
    > "$OUT/round0_s$i.log" 2>&1 &
done
wait_all
$PY -m bayes_inverse.inference.empirical_prior --dataset "$DATASET" --components $COMPONENTS --likelihood-variance $VARIANCE \
  --prediction closed_loop --from-candidates "$OUT"/round0_s0/round0.npz "$OUT"/round0_s1/round0.npz \
  --out "$OUT/round0/prior.pt" > "$OUT/round0.log" 2>&1
stage round0

sleep_encoder "$OUT/round0/prior.pt" $PROPOSAL_SIMULATIONS $((SEED + 1)) proposal_sims proposal
stage proposal_encoder

for i in 0 1; do
  $FIT --shard $i 2 --windows $EPISODES --init-prior "$OUT/round0/prior.pt" --proposal-model "$OUT/proposal/model.pt" \
    --save-candidates "$OUT/round1_s$i" --out "$OUT/round1_s$i/prior.pt" > "$OUT/round1_s$i.log" 2>&1 &
done
wait_all
$PY -m bayes_inverse.inference.empirical_prior --dataset "$DATASET" --components $COMPONENTS --likelihood-variance $VARIANCE \
  --prediction closed_loop --from-candidates "$OUT"/round1_s0/round0.npz "$OUT"/round1_s1/round0.npz --out "$OUT/prior.pt" > "$OUT/prior.log" 2>&1
stage round1

if [ "$SLEEP_EPISODES" -gt 0 ]; then  # one process: the episodes are simulated in one batch
  $KL --model "$OUT/prior.pt" --sleep-episodes $SLEEP_EPISODES --seed $((SEED + 11)) \
    --posterior-components $POSTERIOR_COMPONENTS $ENCODER_FLAGS --out "$OUT/encoder" > "$OUT/encoder.log" 2>&1
else
  sleep_encoder "$OUT/prior.pt" $SIMULATIONS $((SEED + 11)) sims encoder
fi
cp "$OUT/encoder/model.pt" "$OUT/model.pt"
stage encoder
