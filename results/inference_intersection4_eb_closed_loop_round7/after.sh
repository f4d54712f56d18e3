#!/bin/bash
# Runs after round 7's two shards: the tied refit, 75,000 sleep simulations (two workers), the encoder, its ratings.
cd /work/main
set -u
L=runs/eb4_r7/pipeline.log
log() { echo "$(date +%T) $*" >> $L; }
while [ ! -f runs/eb4_r7/end ]; do sleep 20; done
log "round 7 shards ended"
for i in 0 1; do [ -f runs/eb4_r7/r7_s$i.pt ] || { log "shard $i failed"; exit 1; }; done
OMP_NUM_THREADS=1 .venv/bin/python -m bayes_inverse.inference.empirical_bayes --dataset data/intersection4.npz --components 8 \
  --likelihood-variance 0.1 --prediction closed_loop_braking --outlier-share 0.05 --outlier-variance 1.0 \
  --from-candidates runs/eb4_r7/r7_s{0,1}/round0.npz --prior-factors players --threads 1 \
  --out runs/eb4_r7/r7_tied.pt > runs/eb4_r7/refit.log 2>&1 || { log "refit failed"; exit 1; }
log "refit done"
worker() {
  for s in "$@"; do
    OMP_NUM_THREADS=1 .venv/bin/python -m bayes_inverse.inference.training.forward_kl --model runs/eb4_r7/r7_tied.pt \
      --dataset data/intersection4.npz --simulations 12500 --solve-batch 2048 --seed $s --threads 1 \
      --save-simulations runs/eb4_r7_sleep/sims_s$s.npz --simulate-only > runs/eb4_r7_sleep/shard_s$s.log 2>&1
    log "sleep seed $s rc=$?"
  done
}
worker 1 2 5 & P1=$!; worker 3 4 6 & P2=$!; wait $P1; wait $P2
for s in 1 2 3 4 5 6; do [ -f runs/eb4_r7_sleep/sims_s$s.npz ] || { log "sims $s missing"; exit 1; }; done
OMP_NUM_THREADS=2 .venv/bin/python -m bayes_inverse.inference.training.forward_kl --model runs/eb4_r7/r7_tied.pt --dataset data/intersection4.npz \
  --from-simulations runs/eb4_r7_sleep/sims_s{1,2,3,4,5,6}.npz --seed 0 \
  --posterior-components 8 --epochs 150 --threads 2 --out runs/eb4_r7_sleep/k8_75k > runs/eb4_r7_sleep/train.log 2>&1 || { log "train failed"; exit 1; }
log "encoder trained"
M=runs/eb4_r7_sleep/k8_75k
OMP_NUM_THREADS=1 .venv/bin/python -m bayes_inverse.inference.quality.report --model $M/model.pt --dataset data/intersection4.npz \
  --windows 300 --is-windows 200 --is-samples 64 --reference-proposal modes --no-learned-prior-exact --mle-calls 1 \
  --seed 0 --out $M/report_ref > $M/report_ref.log 2>&1 &
R=$!
OMP_NUM_THREADS=1 .venv/bin/python research/calibration_noisy_windows.py --dataset data/intersection4.npz \
  --models runs/eb4_r6_sleep/k8_75k/model.pt $M/model.pt --windows 300 --out $M/calibration_noisy_windows.json > $M/cal.log 2>&1
log "noisy calibration rc=$?"
OMP_NUM_THREADS=1 .venv/bin/python research/sleep_calibration.py --dataset data/intersection4.npz \
  --simulations runs/eb4_r7_sleep/sims_s1.npz --models $M/model.pt --draws 600 --seed 7 --out $M/sleep_calibration.json > $M/sleepcal.log 2>&1
log "sleep calibration rc=$?"
OMP_NUM_THREADS=1 .venv/bin/python research/prior_per_human.py --models runs/eb4_r6/r6_tied.pt runs/eb4_r7/r7_tied.pt \
  --out runs/eb4_r7/prior_per_human.json > runs/eb4_r7/pph.log 2>&1
log "prior per human rc=$?"
wait $R; log "report rc=$?"
