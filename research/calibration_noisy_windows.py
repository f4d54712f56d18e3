"""Experiment (issue: inference quality): calibration where the observation model is right.

Bayesian posteriors are calibrated on data drawn from the model: ``theta`` from the prior and
the window from the observation model, ``y = T(theta; x_k) + noise``. The data's windows are
nearly noiseless, so even an exact model's posterior (one whose prediction at the truth *is*
the window, as the closed-loop prediction's is) has the truth at its likelihood's peak and
covers it more often than nominal. This script rates each model's amortized posterior, on the
report's held-out windows (``report --windows --seed``), twice: on the windows as they are,
and on the same windows with the model's own noise added (``--noise-draws`` independent
draws; Gaussian of variance ``likelihood_variance`` in the model's z-scored feature units,
or for a robust model its mixture, ``StructuredVAE.observation_noise``),
where a posterior that is the model's exact one is calibrated. Per set: the posterior mean's
error and the coverage of the truth by the 50 % and 90 % highest-density regions, overall, per
true mode and per informativeness group (the report's groups). No solve. ::

    python research/calibration_noisy_windows.py --dataset data/intersection.npz \\
        --models runs/eb_cl_sleep/model.pt inference/checkpoints/intersection_eb_episodes_noisy.pt
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.belief import Belief
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.quality.posterior_metrics import coverage, coverage_standard_error, hdr_rank
from bayes_inverse.inference.quality.report import informativeness, report_windows
from result_output import emit


def rate_samples(samples: torch.Tensor, truth: torch.Tensor, groups: dict, weights: torch.Tensor | None = None,
                 episodes: np.ndarray | None = None) -> dict:
    """Mean error and 50 % / 90 % coverage of ``truth (B, h)`` by the (weighted) posterior
    samples ``(B, S, h)``, per group (boolean masks over the ``B`` windows). With ``episodes
    (B,)``: also how many episodes a group's windows come from and the coverages' standard
    errors with each episode one cluster (``coverage_standard_error``)."""
    mean = samples.mean(1) if weights is None else (weights[..., None] * samples).sum(1)
    err = (mean - truth).norm(dim=-1)
    ranks = hdr_rank(samples, truth, weights=weights)
    out = {}
    for name, m in groups.items():
        if m.any():
            c = coverage(ranks, m, levels=(0.5, 0.9))
            out[name] = {"windows": int(m.sum()), "mean_error": float(err[torch.as_tensor(m)].mean()),
                         "coverage_50": c["0.50"], "coverage_90": c["0.90"]}
            if episodes is not None:
                out[name].update(episodes=len(np.unique(np.asarray(episodes)[m])),
                                 se_50=coverage_standard_error(ranks, m, episodes, 0.5),
                                 se_90=coverage_standard_error(ranks, m, episodes, 0.9))
    return out


def rate(model, windows: torch.Tensor, truth: torch.Tensor, groups: dict, samples: int, seed: int, before=None,
         theta_known=None, episodes=None) -> dict:
    """``rate_samples`` of ``model``'s posterior on ``windows`` (start states ``before`` and known
    parameters ``theta_known``, for an encoder that takes them)."""
    post = Belief(model, samples).posterior_samples(windows.float(), generator=torch.Generator().manual_seed(seed),
                                                    before=before, theta_known=theta_known).double()
    return rate_samples(post, truth, groups, episodes=episodes)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--models", nargs="+", required=True)
    ap.add_argument("--windows", type=int, default=500, help="the report's held-out windows")
    ap.add_argument("--seed", type=int, default=0, help="the report's seed (the windows), and the noise's and samples'")
    ap.add_argument("--samples", type=int, default=1000, help="posterior draws per window")
    ap.add_argument("--noise-draws", type=int, default=2, help="independent noisy copies of the windows")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.noise_draws < 1 or args.samples < 2:
        ap.error(f"--noise-draws must be >= 1 and --samples >= 2, got {args.noise_draws} and {args.samples}")
    torch.set_num_threads(1)
    data = WindowDataset.load(args.dataset)
    _, sub = report_windows(data, args.windows, args.seed)
    out = {"dataset": args.dataset, "windows": len(sub), "noise_draws": args.noise_draws, "models": {}}
    for path in args.models:
        model = load_model(path)
        sc = model.scenario
        sc.check_config(data.config, what=f"dataset {args.dataset}")
        truth = torch.as_tensor(np.asarray(sc.hidden(sub.theta)), dtype=torch.float64)
        groups = {"all": np.ones(len(sub), dtype=bool),  # the report's groups
                  **{f"mode {name}": sub.modes == k for k, name in enumerate(sc.mode_names)}, **informativeness(sc, sub)}
        windows = torch.as_tensor(sub.windows, dtype=torch.float64)
        ctx = {"before": torch.as_tensor(sub.before), "theta_known": sc.known_parameters(torch.as_tensor(sub.theta)),
               "episodes": sub.episode}
        row = {"likelihood_variance": model.config.likelihood_variance, "prediction": model.config.prediction,
               "encoder_context": model.config.encoder_context,
               "noiseless": rate(model, windows, truth, groups, args.samples, args.seed, **ctx)}
        g = torch.Generator().manual_seed(args.seed + 1)
        noisy = [rate(model, windows + model.observation_noise(windows.shape, g) * model.feature_std.double(), truth, groups,
                      args.samples, args.seed + 1 + d, **ctx) for d in range(args.noise_draws)]
        # the draws' mean; a standard error is the draws' mean too (they share the episodes, so it is not divided down)
        row["noisy"] = {name: {k: (v if k in ("windows", "episodes") else float(np.mean([n[name][k] for n in noisy])))
                               for k, v in noisy[0][name].items()} for name in noisy[0]}
        out["models"][path] = row
    emit(out, args.out)


if __name__ == "__main__":
    main()
