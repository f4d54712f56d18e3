#!/bin/bash
# A closed-loop empirical-Bayes model of a 2-player scenario from nothing but its dataset: no
# earlier model, no open-loop chain. Two worker processes (one per core) run each stage.
#
#   recipes/closed_loop_model_from_scratch.sh data/intersection.npz runs/cl_scratch
#
# 1. Round 0: `START_EPISODES` training episodes per shard, candidates from the box's uniform
#    distribution in adapted stages (`--adapt-stages`); the shards pooled by EM. This prior only
#    starts round 1 and its proposals: from the box a few candidates per episode carry its weight
#    (median ESS about 4 of 60), which widens the modes EM fits to them.
# 2. A quick sleep encoder of that prior (`PROPOSAL_SIMULATIONS` simulations).
# 3. Round 1: `FIRST_EPISODES` training episodes per shard (default 140, half of the 2-player
#    intersection's; `all`: every one), proposed by that encoder's posteriors; the round's prior
#    is EM on these candidates alone (OUT/round1/prior.pt). Every episode in round 1 took about
#    twice as long, for a model within the same errors (docs/research-log/from-box-profile-and-cheaper-round-1.md).
# 4. That prior's sleep encoder (OUT/encoder1): `SIMULATIONS` window simulations made in two
#    shards (start states of random training windows). With SLEEP_EPISODES=N > 0 it trains
#    instead on the windows of N closed-loop episodes simulated from the prior (`forward_kl
#    --sleep-episodes`: each window's start state the one its own episode reached, as in the
#    data); on the 2-player intersection that calibrated no better (docs/research-log/whose-miscalibration.md, "Whose
#    miscalibration is it?").
# 5. Rounds 2, ..., ROUNDS (default 2): `LATER_EPISODES` training episodes per shard (default 140,
#    half of the 2-player intersection's; at most every one; round r's seed SEED + r - 1 picks
#    them), from the last round's prior and proposed by its encoder, then that round's prior and
#    encoder as in 3 and 4. On the 2-player intersection round 2 narrows the modes round 1 leaves
#    wide; scoring every episode in it took 43 min instead of 17 and calibrated no better
#    (docs/research-log/two-player-from-box-round-2.md).
# Run it from the repository root. The model is OUT/model.pt, the last round's encoder (load it
# with `inference.checkpoints.load_model`), and its prior OUT/prior.pt. Each stage's wall time,
# counted from the start, goes to OUT/timings.txt. With RESUME=1 the script continues a run in OUT
# (interrupted, or with fewer ROUNDS): the stages listed there are skipped and the clock goes on
# from the last one's time (the settings are not checked: give the run's own). Settings by
# environment variables: START_EPISODES (round 0, per shard), FIRST_EPISODES (round 1, per shard,
# or `all`), LATER_EPISODES (rounds 2 and later, per shard), CANDIDATES, COMPONENTS,
# POSTERIOR_COMPONENTS, VARIANCE, PROPOSAL_SIMULATIONS, SLEEP_EPISODES, SIMULATIONS, ROUNDS, SEED,
# RESUME and ENCODER_FLAGS (e.g. --encoder-context).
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
FIRST_EPISODES=${FIRST_EPISODES:-140}
LATER_EPISODES=${LATER_EPISODES:-140}
ROUNDS=${ROUNDS:-2}
SEED=${SEED:-0}
ENCODER_FLAGS=${ENCODER_FLAGS:-}
PY=${PY:-.venv/bin/python}
export OMP_NUM_THREADS=1
[ "$ROUNDS" -ge 1 ] 2>/dev/null || { echo "ROUNDS must be a whole number >= 1, got '$ROUNDS'" >&2; exit 2; }
[ "$FIRST_EPISODES" = all ] || [ "$FIRST_EPISODES" -ge 1 ] 2>/dev/null || { echo "FIRST_EPISODES must be 'all' or a whole number >= 1, got '$FIRST_EPISODES'" >&2; exit 2; }
[ "$LATER_EPISODES" -ge 1 ] 2>/dev/null || { echo "LATER_EPISODES must be a whole number >= 1, got '$LATER_EPISODES'" >&2; exit 2; }
mkdir -p "$OUT"
source "$(dirname "$0")/workers.sh"
TRAIN=$(training_episodes "$DATASET")
EPISODES=$(( (TRAIN + 1) / 2 ))  # every training episode, half in each shard
FIRST=$EPISODES
[ "$FIRST_EPISODES" = all ] || FIRST=$(( FIRST_EPISODES < EPISODES ? FIRST_EPISODES : EPISODES ))
LATER=$(( LATER_EPISODES < EPISODES ? LATER_EPISODES : EPISODES ))
FIT="$PY -m bayes_inverse.inference.empirical_bayes --dataset $DATASET --components $COMPONENTS
     --likelihood-variance $VARIANCE --prediction closed_loop --episode-windows 5 --noisy-windows
     --candidates $CANDIDATES --rounds 1 --widen 3 --proposal-widen 2.0 --threads 1"
KL="$PY -m bayes_inverse.inference.training.forward_kl --dataset $DATASET --threads 1 --quiet"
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
pool() {  # ROUND: EM on both shards' kept candidates, the round's prior OUT/ROUND/prior.pt
  $PY -m bayes_inverse.inference.empirical_bayes --dataset "$DATASET" --components $COMPONENTS --likelihood-variance $VARIANCE \
    --prediction closed_loop --from-candidates "$OUT/$1_s0/round0.npz" "$OUT/$1_s1/round0.npz" \
    --out "$OUT/$1/prior.pt" > "$OUT/$1.log" 2>&1
}
model_encoder() {  # ROUND: the round's prior's sleep encoder in OUT/encoderROUND
  local r=$1 seed=$((SEED + 1 + 10 * $1))  # round 1: seed 11, as before rounds were added
  if [ "$SLEEP_EPISODES" -gt 0 ]; then  # one process: the episodes are simulated in one batch
    $KL --model "$OUT/round$r/prior.pt" --sleep-episodes $SLEEP_EPISODES --seed $seed \
      --posterior-components $POSTERIOR_COMPONENTS $ENCODER_FLAGS --out "$OUT/encoder$r" > "$OUT/encoder$r.log" 2>&1
  else
    sleep_encoder "$OUT/round$r/prior.pt" $SIMULATIONS $seed sims$r encoder$r
  fi
}

if ! finished round0; then
  for i in 0 1; do
    $FIT --seed $SEED --shard $i 2 --windows $START_EPISODES --adapt-stages 3 --save-candidates "$OUT/round0_s$i" \
      --out "$OUT/round0_s$i/prior.pt" > "$OUT/round0_s$i.log" 2>&1 &
  done
  wait_all
  pool round0
  stage round0
fi

if ! finished proposal_encoder; then
  sleep_encoder "$OUT/round0/prior.pt" $PROPOSAL_SIMULATIONS $((SEED + 1)) proposal_sims proposal
  stage proposal_encoder
fi

for r in $(seq 1 "$ROUNDS"); do
  if [ "$r" = 1 ]; then init="$OUT/round0/prior.pt" proposal="$OUT/proposal/model.pt" seed=$SEED episodes=$FIRST
  else init="$OUT/round$((r - 1))/prior.pt" proposal="$OUT/encoder$((r - 1))/model.pt" seed=$((SEED + r - 1)) episodes=$LATER
  fi
  for f in "$init" "$proposal"; do  # e.g. a RESUME of a folder of another layout
    [ -f "$f" ] || { echo "no $f, which round $r starts from: its stage did not finish in $OUT" >&2; exit 2; }
  done
  if ! finished round$r; then
    for i in 0 1; do
      $FIT --seed $seed --shard $i 2 --windows $episodes --init-prior "$init" --proposal-model "$proposal" \
        --save-candidates "$OUT/round${r}_s$i" --out "$OUT/round${r}_s$i/prior.pt" > "$OUT/round${r}_s$i.log" 2>&1 &
    done
    wait_all
    pool round$r
    stage round$r
  fi
  if ! finished encoder$r; then
    model_encoder $r
    stage encoder$r
  fi
done
for f in prior.pt prior.json prior.fit.json; do cp "$OUT/round$ROUNDS/$f" "$OUT/$f"; done
cp "$OUT/encoder$ROUNDS/model.pt" "$OUT/model.pt"
