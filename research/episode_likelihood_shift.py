"""Experiment (issue: inference quality): how sharply do an episode's windows pin one human's
goal coordinate, under a model's observation model?

For training episodes whose human ``k`` is in its own mode ``--mode`` (the part ``k`` of the
scenario's joint mode names ``"a/b/c"``; a plain name for one human), the log-likelihood of the
episode's ``--episode-windows`` windows together (``empirical_prior``'s unit: one parameter
vector, the windows' likelihoods multiplied) at the truth with one hidden coordinate moved by
each of ``--shifts`` (the other coordinates at the truth; the data's windows as they are, so
the truth's is the peak up to the prediction's error). Reports per human and coordinate the
median and the smallest over episodes, per shift. A median drop of ``d`` nats at shift ``s``
says a Gaussian posterior of about ``s / sqrt(2 d)`` per episode. One batched rollout or solve
per window and shift. ::

    python research/episode_likelihood_shift.py --model runs/eb4_cl/r1.pt --dataset data/intersection4.npz \\
        --mode left --pairs 0 0 0 1 1 0 1 1 2 0 2 1 [--episodes 8] [--out ...]
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.empirical_bayes.empirical_prior import episode_window_rows
from bayes_inverse.inference.quality.prior_summaries import human_dim, own_modes
from bayes_inverse.inference.refinement import log_likelihood
from result_output import emit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--mode", required=True, help="the human's own mode (e.g. left)")
    ap.add_argument("--pairs", type=int, nargs="+", required=True, help="human, coordinate within its slice, ...")
    ap.add_argument("--shifts", type=float, nargs="+", default=(-0.07, -0.035, 0.0, 0.035, 0.07))
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--episode-windows", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if len(args.pairs) % 2:
        raise SystemExit(f"--pairs takes human, coordinate pairs, got {args.pairs}")
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    sc = model.scenario
    train, _ = WindowDataset.load(args.dataset, sc).split()
    groups = episode_window_rows(train, args.episode_windows)
    own, h = own_modes(sc), human_dim(sc)  # (modes, humans) names; each human's coordinates
    humans = own.shape[1]
    shifts = torch.tensor(args.shifts, dtype=torch.float64)
    rows_out = []
    for k, c in zip(args.pairs[::2], args.pairs[1::2]):
        if not (0 <= k < humans and 0 <= c < h):
            raise SystemExit(f"human {k}, coordinate {c}: the scenario has {humans} humans of {h} coordinates")
        pick = np.where(own[train.modes[groups[:, 0]], k] == args.mode)[0][: args.episodes]
        if not len(pick):
            raise SystemExit(f"no training episode whose human {k} is in mode {args.mode!r}")
        rows = groups[pick].reshape(-1)
        theta = torch.as_tensor(train.theta[rows], dtype=torch.float64)
        hidden = torch.as_tensor(np.asarray(sc.hidden(train.theta[rows])), dtype=torch.float64)
        cand = hidden[:, None].repeat(1, len(shifts), 1)
        cand[:, :, k * h + c] += shifts
        ll = log_likelihood(model, cand, torch.as_tensor(train.windows[rows], dtype=torch.float64),
                            torch.as_tensor(train.before[rows], dtype=torch.float64), sc.known_parameters(theta))
        ll = ll.view(len(pick), groups.shape[1], -1).sum(1)
        rows_out.append({"human": k, "coordinate": c, "episodes": len(pick),
                         "median_log_likelihood": ll.median(0).values.tolist(), "smallest_log_likelihood": ll.min(0).values.tolist()})
    emit({"model": args.model, "prediction": model.config.prediction, "likelihood_variance": model.config.likelihood_variance,
          "outlier_share": model.config.outlier_share, "mode": args.mode, "shifts": args.shifts, "profiles": rows_out}, args.out)


if __name__ == "__main__":
    main()
