#!/bin/bash
# One more round of a closed-loop empirical-Bayes chain: from an earlier round's prior and its
# sleep encoder to the next round's prior and sleep encoder. Two worker processes (one per core)
# run each stage.
#
#   git show d7d9a6e:inference/checkpoints/intersection4_eb_closed_loop.pt > runs/round6_encoder.pt  # round 6's model
#   git show d7d9a6e:inference/checkpoints/intersection4_eb_closed_loop.json > runs/round6_encoder.json
#   recipes/closed_loop_eb_round.sh data/intersection4.npz runs/eb4_r6/r6_tied.fit.json \
#       runs/round6_encoder.pt runs/eb4_r7      # the 4-player round 7 (the shipped model)
#
# (the shipped intersection4_eb_closed_loop is round 7 itself: given as PROPOSAL it runs a round 8)
#
# 1. The round: every training episode, half in each of two shards. The candidates are proposed by
#    PROPOSAL's amortized posteriors (a trained model of the scenario) and searched (ROUND_FLAGS);
#    EM starts from PRIOR (a model file, or a fit's record .fit.json).
# 2. The refit: EM on both shards' kept candidates, OUT/prior.pt (its record OUT/prior.fit.json).
# 3. The sleep phase: SLEEP_SHARDS shards of SHARD_SIMULATIONS closed-loop simulations of that
#    prior (seeds 1, 2, ...), one worker per core.
# 4. The encoder on all of them: OUT/model.pt (load it with `inference.checkpoints.load_model`).
# Run it from the repository root. Each stage's wall time goes to OUT/timings.txt. The defaults
# are the 4-player chain's (rounds 6 and 7): settings by environment variables CANDIDATES, SEED,
# MODEL_FLAGS (the observation model and the prior's form, for the round and the refit),
# ROUND_FLAGS (the search), SLEEP_SHARDS, SHARD_SIMULATIONS, SOLVE_BATCH, POSTERIOR_COMPONENTS,
# EPOCHS, ENCODER_FLAGS (e.g. --encoder-context) and ENCODER_THREADS.
set -euo pipefail
USAGE="usage: $0 DATASET PRIOR PROPOSAL OUT"
DATASET=${1:?$USAGE}
PRIOR=${2:?$USAGE}
PROPOSAL=${3:?$USAGE}
OUT=${4:?$USAGE}
CANDIDATES=${CANDIDATES:-40}
SEED=${SEED:-26}
MODEL_FLAGS=${MODEL_FLAGS:---components 8 --likelihood-variance 0.1 --prediction closed_loop_braking --outlier-share 0.05 --outlier-variance 1.0 --prior-factors players}
ROUND_FLAGS=${ROUND_FLAGS:---episode-windows 5 --noisy-windows --widen 3 --proposal-widen 1.5 --episode-proposal product --adapt-stages 2 --adapt-method gauss_newton --newton-iterations 4 --newton-differences forward}
SLEEP_SHARDS=${SLEEP_SHARDS:-6}
SHARD_SIMULATIONS=${SHARD_SIMULATIONS:-12500}
SOLVE_BATCH=${SOLVE_BATCH:-2048}
POSTERIOR_COMPONENTS=${POSTERIOR_COMPONENTS:-8}
EPOCHS=${EPOCHS:-150}
ENCODER_FLAGS=${ENCODER_FLAGS:-}
ENCODER_THREADS=${ENCODER_THREADS:-2}
PY=${PY:-.venv/bin/python}
export OMP_NUM_THREADS=1
for f in "$DATASET" "$PRIOR" "$PROPOSAL"; do [ -f "$f" ] || { echo "no such file: $f" >&2; exit 2; }; done
mkdir -p "$OUT"
source "$(dirname "$0")/workers.sh"
TRAIN=$(training_episodes "$DATASET")
EPISODES=$(( (TRAIN + 1) / 2 ))  # every training episode, half in each shard
EB="$PY -m bayes_inverse.inference.empirical_bayes --dataset $DATASET $MODEL_FLAGS --threads 1"
KL="$PY -m bayes_inverse.inference.training.forward_kl --dataset $DATASET --model $OUT/prior.pt"

for i in 0 1; do
  $EB $ROUND_FLAGS --windows $EPISODES --candidates $CANDIDATES --rounds 1 --init-prior "$PRIOR" \
    --proposal-model "$PROPOSAL" --seed $SEED --shard $i 2 --save-candidates "$OUT/round_s$i" \
    --out "$OUT/round_s$i.pt" > "$OUT/round_s$i.log" 2>&1 &
done
wait_all
stage round
$EB --from-candidates "$OUT"/round_s0/round0.npz "$OUT"/round_s1/round0.npz --out "$OUT/prior.pt" > "$OUT/prior.log" 2>&1
stage refit

sleep_worker() {  # the shards of the given seeds, one after another
  local s
  for s in "$@"; do
    $KL --simulations $SHARD_SIMULATIONS --solve-batch $SOLVE_BATCH --seed $s --threads 1 \
      --save-simulations "$OUT/sims_s$s.npz" --simulate-only > "$OUT/sims_s$s.log" 2>&1 || return 1
  done
}
SEEDS=($(seq 1 $SLEEP_SHARDS))
sleep_worker $(printf '%s\n' "${SEEDS[@]}" | awk 'NR % 2 == 1') &
sleep_worker $(printf '%s\n' "${SEEDS[@]}" | awk 'NR % 2 == 0') &
wait_all
stage sleep
OMP_NUM_THREADS=$ENCODER_THREADS $KL --from-simulations $(printf "$OUT/sims_s%s.npz " "${SEEDS[@]}") --seed 0 \
  --posterior-components $POSTERIOR_COMPONENTS --epochs $EPOCHS $ENCODER_FLAGS --threads $ENCODER_THREADS \
  --out "$OUT/encoder" > "$OUT/encoder.log" 2>&1
cp "$OUT/encoder/model.pt" "$OUT/model.pt"
stage encoder
