"""Experiment (issue: inference quality): how sharply do windows pin one hidden coordinate?

For training windows of one mode, grouped by where the window starts in its episode, the
observation model's log-likelihood is evaluated along one hidden coordinate on a grid, the
other coordinates at the window's truth (one batched game solve per window and grid point).
Reported per group: how many nats the likelihood varies over the whole grid (median over
windows; below 1 the coordinate is practically not identified by the window), and the
median offset of the grid's best point from the truth.

    python research/likelihood_profile.py --model inference/checkpoints/intersection_eb.pt \\
        --dataset data/intersection.npz --mode straight --coordinate 1 [--grid -0.59 -0.30 30]

Result (2026-12-18, ``docs/research-log/sharper-observation-models.md``):
the straight goal's y varies the likelihood (variance 0.1) by 0.02-0.24 nats over the whole
box below step 50 and by 1.5 nats in the episodes' last windows; the best point is the truth.
"""
from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.refinement import log_likelihood


def profile(model, data: WindowDataset, coordinate: int, grid: torch.Tensor) -> torch.Tensor:
    """Log-likelihoods ``(B, G)`` of the windows of ``data`` with hidden coordinate
    ``coordinate`` set to each grid value, the others at the truth (``-inf``: failed solve)."""
    sc = model.scenario
    hidden = torch.as_tensor(np.asarray(sc.hidden(data.theta)), dtype=torch.float64)
    cand = hidden[:, None].repeat(1, len(grid), 1)
    cand[..., coordinate] = grid
    theta = torch.as_tensor(data.theta, dtype=torch.float64)
    return log_likelihood(model, cand, torch.as_tensor(data.windows), torch.as_tensor(data.before, dtype=torch.float64),
                          sc.known_parameters(theta))


def load_mode_setup(model_path: str, dataset: str, mode: str, coordinate: int):
    """``(model, training windows, index of mode)`` for a script that studies one hidden
    ``coordinate`` on the windows of one ``mode``; exits with a clear message on a bad mode,
    coordinate or a dataset of another scenario configuration."""
    model = load_model(model_path)
    sc = model.scenario
    data = WindowDataset.load(dataset)
    sc.check_config(data.config, what=f"dataset {dataset}")
    if mode not in sc.mode_names:
        raise SystemExit(f"--mode must be one of {list(sc.mode_names)}, got {mode!r}")
    if not 0 <= coordinate < sc.hidden_dim:
        raise SystemExit(f"--coordinate must be in [0, {sc.hidden_dim}), got {coordinate}")
    train, _ = data.split()
    return model, train, list(sc.mode_names).index(mode)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--mode", required=True, help="a mode name of the scenario (Scenario.mode_names)")
    ap.add_argument("--coordinate", type=int, required=True, help="index of the hidden coordinate")
    ap.add_argument("--grid", type=float, nargs=3, default=(-0.59, -0.30, 30), metavar=("LOW", "HIGH", "N"))
    ap.add_argument("--bins", type=int, nargs="+", default=(0, 20, 40, 50, 61), help="edges of the window-start groups")
    ap.add_argument("--windows", type=int, default=40, help="windows per group")
    ap.add_argument("--likelihood-variance", type=float, default=0.0, help="replaces the model's (0: the model's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    model, train, k = load_mode_setup(args.model, args.dataset, args.mode, args.coordinate)
    if args.likelihood_variance:
        model.config = dataclasses.replace(model.config, likelihood_variance=args.likelihood_variance)
    sc = model.scenario
    grid = torch.linspace(args.grid[0], args.grid[1], int(args.grid[2]), dtype=torch.float64)
    rng = np.random.default_rng(args.seed)
    groups = []
    for lo, hi in zip(args.bins[:-1], args.bins[1:]):
        pool = np.flatnonzero((train.modes == k) & (train.start >= lo) & (train.start < hi))
        if len(pool) == 0:
            continue
        sub = train.subset(np.sort(rng.choice(pool, min(args.windows, len(pool)), replace=False)))
        ll = profile(model, sub, args.coordinate, grid)
        ok = torch.isfinite(ll).all(-1)
        truth = torch.as_tensor(np.asarray(sc.hidden(sub.theta)), dtype=torch.float64)[:, args.coordinate]
        best = grid[ll.argmax(-1)]
        groups.append({"start": [lo, hi], "windows": len(sub), "complete": int(ok.sum()),
                       "loglik_range_median": float((ll.max(-1).values - ll.min(-1).values)[ok].median()),
                       "best_minus_truth_median": float((best - truth)[ok].median())})
    print(json.dumps({"model": args.model, "dataset": args.dataset, "mode": args.mode, "coordinate": args.coordinate,
                      "grid": list(args.grid), "likelihood_variance": model.config.likelihood_variance,
                      "groups": groups}, indent=1))


if __name__ == "__main__":
    main()
