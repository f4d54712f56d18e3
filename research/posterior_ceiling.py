"""Experiment (issue: inference quality): how close can *any* learned prior bring the exact posterior to the reference?

The report's posterior targets are measured against the importance-sampling reference: the
exact posterior under the scenario's *true* prior and the model's observation model. Every
VAE measured so far has been bounded by the exact posterior under its own learned prior
(``report``'s "exact under the learned prior", 0.208-0.245 from the reference on the
intersection), and the energy-distance target is 0.15. This script measures what the
observation model allows a prior learned from unlabeled training windows to reach, with no
network in the loop:

1. The report's windows and reference: the same 500 held-out windows, the same
   ``--is-windows`` of them and the same reference draws as ``inference.report`` with the same
   seed and sizes (the draws of its generator are replayed in order).
2. The estimator's floor: the energy distance between the two halves of each window's
   reference draws (each half's weights renormalized): what two independent references of
   ``is-samples / 2`` draws differ by (plain and unbiased, ``posterior_metrics.energy_distance``).
3. The observation model's best two-mode prior *on training windows*: ``empirical_prior.em_fit``
   (EM on the importance-sampling estimate of the training windows' marginal likelihood,
   candidates from the true prior widened ``--widen`` times, one solve each). This is what a
   generative model that fitted its training windows perfectly would learn, if its prior family
   holds two diagonal Gaussians.
4. The exact posterior under that fitted prior, on the reference's windows, two ways: (a) the
   reference's own draws reweighted by ``pi_fit / pi_true`` (no solve; shares the reference's
   draws, so its distance to the reference is low-noise), (b) ``--is-samples`` fresh draws of
   the fitted prior per window, weighted by the observation model (independent of the
   reference, as every posterior the report compares). Both against the reference: energy
   distance, posterior-mean error, 50 / 90 % HDR coverage, mass on each mode, ESS.

If (b) is well under the target and (2) is small, a model whose prior reaches the fitted one
can meet the target; if not, the target is beyond this observation model and these windows.

    python research/posterior_ceiling.py --model inference/checkpoints/intersection_bounded.pt \
        --dataset data/intersection.npz [--is-windows 200] [--is-samples 500] [--fit-windows 300] [--candidates 300]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.empirical_bayes.empirical_prior import em_fit
from bayes_inverse.inference.latent_prior import shared_mixture_log_density
from bayes_inverse.inference.quality.posterior_metrics import (
    CALIBRATION_LEVELS,
    coverage,
    energy_distance,
    hdr_rank,
    mode_mass,
)
from bayes_inverse.inference.quality.report import importance_posterior
from bayes_inverse.inference.refinement import log_likelihood

Tensor = torch.Tensor


def _prior_ceiling():
    """``research/prior_ceiling.py`` as a module (the benchmarks folder is not a package)."""
    spec = importlib.util.spec_from_file_location("prior_ceiling", Path(__file__).with_name("prior_ceiling.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _normalized(w: Tensor) -> Tensor:
    return w / w.sum(-1, keepdim=True)


def summarize(sc, samples: Tensor, weights: Tensor, ref: tuple[Tensor, Tensor], truth: Tensor, theta) -> dict:
    """Energy distance to the reference ``ref = (samples, weights)``, posterior-mean error,
    HDR coverage of the truth, mass on each mode and median ESS of weighted samples ``(B, S, h)``."""
    ed = energy_distance(ref[0], ref[1], samples, weights)
    mean = (weights[..., None] * samples).sum(1)
    cov = coverage(hdr_rank(samples, truth, weights=weights), np.ones(len(truth), dtype=bool), CALIBRATION_LEVELS)
    mm = mode_mass(sc, samples, theta, weights)
    return {"energy_distance_to_reference": float(ed.mean()), "energy_distance_median": float(ed.median()),
            "energy_distance_unbiased": float(energy_distance(ref[0], ref[1], samples, weights, unbiased=True).mean()),
            "posterior_mean_error": float((mean - truth).norm(dim=-1).mean()),
            "coverage_50": cov["0.50"], "coverage_90": cov["0.90"],
            "median_effective_sample_size": float((1.0 / (weights**2).sum(-1)).median()),
            **{f"mass_{m}": float(mm[:, k].mean()) for k, m in enumerate(sc.mode_names)}}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="the model whose observation model (horizon, variance) to use")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--windows", type=int, default=500, help="the report's held-out windows")
    ap.add_argument("--is-windows", type=int, default=200)
    ap.add_argument("--is-samples", type=int, default=500)
    ap.add_argument("--fit-windows", type=int, default=300, help="training windows the prior is fitted to")
    ap.add_argument("--candidates", type=int, default=300, help="candidates per training window for the fit")
    ap.add_argument("--widen", type=float, default=3.0)
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--out", default=None, help="write the result as JSON here")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    pc = _prior_ceiling()
    model = load_model(args.model)
    sc = model.scenario
    data = WindowDataset.load(args.dataset)
    sc.check_config(data.config, what=f"dataset {args.dataset}")
    train, val = data.split()
    # 1. the report's windows and reference (inference.report.build_report's draws, in order)
    rng = np.random.default_rng(args.seed)
    idx = np.sort(rng.choice(len(val), min(args.windows, len(val)), replace=False))
    sub = val.subset(idx)
    j = np.sort(rng.choice(len(idx), min(args.is_windows, len(idx)), replace=False))
    t0 = time.perf_counter()
    ref_s, ref_w = importance_posterior(model, sub, j, args.is_samples, rng)
    t_ref = time.perf_counter() - t0
    truth = torch.as_tensor(sc.hidden(sub.theta[j]))
    theta_j = sub.theta[j]
    ref = (ref_s, ref_w)
    results = {"model": args.model, "dataset": args.dataset, "is_windows": len(j), "is_samples": args.is_samples,
               "seconds_reference": t_ref, "modes": list(sc.mode_names),
               "posteriors": {"reference (true prior)": summarize(sc, ref_s, ref_w, ref, truth, theta_j)}}
    # 2. the floor: the two halves of the reference's draws
    half = args.is_samples // 2
    both = (ref_w[:, :half].sum(-1) > 0) & (ref_w[:, half:].sum(-1) > 0)  # windows whose halves both carry weight
    a = (ref_s[both][:, :half], _normalized(ref_w[both][:, :half]))
    b = (ref_s[both][:, half:], _normalized(ref_w[both][:, half:]))
    ed_halves = energy_distance(a[0], a[1], b[0], b[1])
    results["floor"] = {"draws_per_half": half, "energy_distance_between_halves": float(ed_halves.mean()),
                        "energy_distance_between_halves_unbiased": float(energy_distance(*a, *b, unbiased=True).mean()),
                        "energy_distance_between_halves_median": float(ed_halves.median())}
    # 3. the observation model's best two-mode prior on training windows
    truth_prior = pc.true_prior(sc)
    K, h = truth_prior[1].shape
    frng = np.random.default_rng(args.seed + 1)
    tidx = np.sort(frng.choice(len(train), min(args.fit_windows, len(train)), replace=False))
    tsub = train.subset(tidx)
    N, S = len(tidx), args.candidates
    cand, log_r = pc.widened_candidates(truth_prior, N, S, args.widen, torch.Generator().manual_seed(args.seed + 2))
    known_t = sc.known_parameters(torch.as_tensor(tsub.theta, dtype=torch.float64))
    t0 = time.perf_counter()
    ll = log_likelihood(model, cand, torch.as_tensor(tsub.windows), torch.as_tensor(tsub.before, dtype=torch.float64), known_t)
    t_fit = time.perf_counter() - t0
    fitted, trace = em_fit(cand, log_r, ll, truth_prior, args.iterations, 1e-3)
    results["fit"] = {"training_windows": N, "candidates": S, "seconds_solves": t_fit,
                      "converged_percent": float(100 * torch.isfinite(ll).double().mean()),
                      "training_windows_mode_share": [float((tsub.modes == k).mean()) for k in range(K)],
                      "true_prior": {"weights": truth_prior[0].exp().tolist(), "means": truth_prior[1].tolist(),
                                     "stds": truth_prior[2].tolist()},
                      "fitted_prior": {"weights": fitted[0].exp().tolist(), "means": fitted[1].tolist(),
                                       "stds": fitted[2].tolist()},
                      "em_trace": trace[:: max(1, len(trace) // 10)]}
    # 4a. the reference's draws reweighted to the fitted prior
    log_ratio = shared_mixture_log_density(ref_s, *fitted) - shared_mixture_log_density(ref_s, *truth_prior)
    w_a = torch.softmax(torch.log(ref_w.clamp(min=1e-300)) + log_ratio, -1)
    results["posteriors"]["fitted prior, the reference's draws reweighted"] = summarize(sc, ref_s, w_a, ref, truth, theta_j)
    # 4b. fresh draws of the fitted prior, weighted by the observation model
    gb = torch.Generator().manual_seed(args.seed + 3)
    B, R = len(j), args.is_samples
    comp = torch.multinomial(fitted[0].exp().expand(B, K), R, replacement=True, generator=gb)
    draws = fitted[1][comp] + fitted[2][comp] * torch.randn(B, R, h, generator=gb, dtype=torch.float64)
    low, high = (torch.as_tensor(v, dtype=torch.float64) for v in (sc.hidden_low, sc.hidden_high))
    draws = torch.minimum(torch.maximum(draws, low), high)
    known_j = sc.known_parameters(torch.as_tensor(theta_j, dtype=torch.float64))
    t0 = time.perf_counter()
    ll_b = log_likelihood(model, draws, torch.as_tensor(sub.windows[j]), torch.as_tensor(sub.before[j], dtype=torch.float64), known_j)
    results["seconds_fitted_prior_draws"] = time.perf_counter() - t0
    w_b = torch.softmax(torch.where(torch.isfinite(ll_b), ll_b, torch.full_like(ll_b, -math.inf)), -1)
    results["posteriors"]["fitted prior, fresh draws"] = summarize(sc, draws, w_b, ref, truth, theta_j)
    text = json.dumps(results, indent=1)
    if args.out:
        Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
