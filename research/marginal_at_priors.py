"""Experiment (issue: inference quality): which prior do the windows' marginal likelihoods
prefer, for the noiseless windows the dataset holds and for the same windows with the
observation model's noise added?

For training windows of one mode starting in ``[start, stop)``, the Monte Carlo estimate
``log mean_j p(y | theta_j)``, ``theta_j`` drawn from a Gaussian prior of that mode, is summed
over the windows for several priors: the mode's true prior (the mean and standard deviation of
the training episodes' parameters) and copies whose ``coordinate`` mean is moved to each of
``--values``. The same parameter draws serve every set of windows (common random numbers), so
the differences between priors are what the comparison reads. An empirical-Bayes fit maximizes
this sum; if the noiseless windows rank a moved prior above the true one while the noisy ones
do not, the fit's offset there is the observation model's noise, not the data. ::

    python research/marginal_at_priors.py --model runs/eb_int_h30_late/prior.pt --dataset data/intersection.npz \\
        --mode straight --coordinate 1 --values -0.573 -0.51 --start 45 61 [--windows 40] [--samples 150]

Result (2026-12-18, ``docs/research-log/``, "Noiseless windows against a noisy observation model"):
on the intersection's straight windows the noiseless ones prefer the goal's y beyond the truth,
the noisy ones the truth.
"""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.refinement import log_likelihood
from likelihood_profile import load_mode_setup  # this folder is on sys.path when run as a script


def log_marginals(model, data: WindowDataset, theta_h: torch.Tensor, windows: torch.Tensor) -> torch.Tensor:
    """``log mean_j p(y_n | theta_nj)`` per window ``(N,)`` for draws ``theta_h (N, S, h)``."""
    sc = model.scenario
    known = sc.known_parameters(torch.as_tensor(data.theta, dtype=torch.float64))
    ll = log_likelihood(model, theta_h, windows, torch.as_tensor(data.before, dtype=torch.float64), known)
    return torch.logsumexp(ll, -1) - math.log(theta_h.shape[1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="its observation model (prediction horizon, variance) is used")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--mode", required=True, help="a mode name of the scenario (Scenario.mode_names)")
    ap.add_argument("--coordinate", type=int, required=True, help="index of the hidden coordinate whose mean moves")
    ap.add_argument("--values", type=float, nargs="+", required=True, help="means of that coordinate to compare")
    ap.add_argument("--start", type=int, nargs=2, default=(0, 61), metavar=("START", "STOP"))
    ap.add_argument("--windows", type=int, default=40)
    ap.add_argument("--samples", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    model, train, k = load_mode_setup(args.model, args.dataset, args.mode, args.coordinate)
    sc = model.scenario
    first = np.unique(train.episode, return_index=True)[1]
    hidden = np.asarray(sc.hidden(train.theta[first]))[train.modes[first] == k]
    mean, std = torch.as_tensor(hidden.mean(0)), torch.as_tensor(hidden.std(0))
    rng = np.random.default_rng(args.seed)
    pool = np.flatnonzero((train.modes == k) & (train.start >= args.start[0]) & (train.start < args.start[1]))
    if len(pool) == 0:
        raise SystemExit(f"no {args.mode} training window starts in [{args.start[0]}, {args.start[1]})")
    sub = train.subset(np.sort(rng.choice(pool, min(args.windows, len(pool)), replace=False)))
    g = torch.Generator().manual_seed(args.seed)
    clean = torch.as_tensor(sub.windows, dtype=torch.float64)
    noise = math.sqrt(model.config.likelihood_variance) * model.feature_std.double()
    noisy = clean + noise * torch.randn(clean.shape, generator=g, dtype=torch.float64)
    eps = torch.randn(len(sub), args.samples, sc.hidden_dim, generator=g, dtype=torch.float64)
    priors = {"true": mean} | {f"{args.coordinate}={v:g}": mean.clone().index_fill_(0, torch.tensor([args.coordinate]), v)
                               for v in args.values}
    rows = {}
    for name, m in priors.items():
        theta_h = (m + std * eps).clamp(model.box_low.double() + 1e-6, model.box_high.double() - 1e-6)
        rows[name] = {kind: float(log_marginals(model, sub, theta_h, w).sum()) for kind, w in (("clean", clean), ("noisy", noisy))}
    for name in rows:
        rows[name] |= {f"{kind}_minus_true": rows[name][kind] - rows["true"][kind] for kind in ("clean", "noisy")}
    print(json.dumps({"model": args.model, "dataset": args.dataset, "mode": args.mode, "coordinate": args.coordinate,
                      "start": list(args.start), "windows": len(sub), "samples": args.samples,
                      "true_prior": {"mean": mean.tolist(), "std": std.tolist()},
                      "likelihood_variance": model.config.likelihood_variance, "sum_log_marginal": rows}, indent=1))


if __name__ == "__main__":
    main()
