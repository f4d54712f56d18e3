#!/bin/bash
# round 6: from round 5's tied prior, its sleep encoder as the product proposal, forward differences
i=$1
OMP_NUM_THREADS=1 exec .venv/bin/python -m bayes_inverse.inference.empirical_bayes --dataset data/intersection4.npz --components 8 \
  --likelihood-variance 0.1 --prediction closed_loop_braking --outlier-share 0.05 --outlier-variance 1.0 \
  --windows 60 --candidates 40 --rounds 1 --episode-windows 5 --noisy-windows --widen 3 --threads 1 \
  --init-prior runs/eb4_r5/r5all_tied.fit.json --prior-factors players \
  --proposal-model runs/eb4_r5_sleep/k8_e150/model.pt --proposal-widen 1.5 --episode-proposal product \
  --adapt-stages 2 --adapt-method gauss_newton --newton-iterations 4 --newton-differences forward \
  --seed 25 --shard $i 2 --save-candidates runs/eb4_r6/r6_s$i --out runs/eb4_r6/r6_s$i.pt
