"""Experiment (issue: inference quality): how wide is the observation model against the data?

The VAE's observation model says ``y = T(theta; x_k) + noise``, noise ``N(0, sigma^2 I)`` in
normalized units (``VAEConfig.likelihood_variance``, 0.5 by default). This script solves the
model's prediction game once per held-out window at the window's *true* hidden parameters and
reports the residual ``y - T(theta_true)`` (normalized): its mean square per element (the
maximum-likelihood ``sigma^2`` if the model were right), per observed feature and per step of
the window, and its quantiles over windows. The data are noise-free closed-loop play, so the
residual is the open-loop prediction's misfit, not noise.

    python research/residual_at_truth.py --model inference/checkpoints/highway.pt \
        --dataset data/highway.npz [--windows 1000] [--prediction-horizon 30]

``--prediction-horizon`` replaces the model's game horizon (the open-loop plan's end effects
reach into the window when it is short); the residual is also given per mode.

Result (2026-12-17, ``docs/research-log/prior-ceiling.md``): 0.009 (highway) and 0.002 (intersection) against the
models' 0.5, growing along the window (the last step 0.045 / 0.015) and concentrated in one
feature.
"""
from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.vae import StructuredVAE


def residuals(model, data: WindowDataset) -> tuple[torch.Tensor, torch.Tensor]:
    """Squared normalized residuals ``(B, W, F)`` of the model's prediction at the windows'
    true parameters, and the solves' convergence ``(B,)``."""
    sc = model.scenario
    theta = torch.as_tensor(data.theta, dtype=torch.float64)
    hidden = torch.as_tensor(np.asarray(sc.hidden(data.theta)), dtype=torch.float64)
    before = torch.as_tensor(data.before, dtype=torch.float64)
    windows = torch.as_tensor(data.windows)
    with torch.no_grad():
        pred, sol = model.predict(hidden, before, sc.known_parameters(theta))
        err = (model.normalize(pred) - model.normalize(windows.to(pred.dtype))) ** 2
    return err, sol.converged


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--windows", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--prediction-horizon", type=int, default=0, help="game horizon of the prediction (0: the model's)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = load_model(args.model)
    if args.prediction_horizon:
        cfg = dataclasses.replace(model.config, prediction_horizon=args.prediction_horizon)
        model = StructuredVAE(model.scenario, cfg, model.feature_mean, model.feature_std)  # the game layer has no weights
    data = WindowDataset.load(args.dataset)
    model.scenario.check_config(data.config, what=f"dataset {args.dataset}")
    _, val = data.split()
    idx = np.sort(np.random.default_rng(args.seed).choice(len(val), min(args.windows, len(val)), replace=False))
    sub = val.subset(idx)
    err, ok = residuals(model, sub)
    e = err[ok]
    modes = np.asarray(sub.modes)[ok.numpy()]
    per_window = e.mean((1, 2)).numpy()
    print(json.dumps({
        "model": args.model, "dataset": args.dataset, "windows": len(idx), "converged": int(ok.sum()),
        "model_likelihood_variance": model.config.likelihood_variance,
        "prediction_horizon": model.config.prediction_horizon or model.scenario.game.horizon,
        "mean_square_residual": float(e.mean()),
        "per_feature": e.mean((0, 1)).tolist(), "per_step": e.mean((0, 2)).tolist(),
        "per_mode": {name: {"windows": int((modes == k).sum()), "mean_square_residual": float(e[modes == k].mean()),
                            "last_step": float(e[modes == k][:, -1].mean())}
                     for k, name in enumerate(model.scenario.mode_names) if (modes == k).any()},
        "per_window_quantiles": dict(zip(["10", "25", "50", "75", "90", "99"],
                                         np.percentile(per_window, [10, 25, 50, 75, 90, 99]).tolist())),
    }, indent=1))


if __name__ == "__main__":
    main()
