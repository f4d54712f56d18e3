"""Experiment (issue: inference quality): how good is the exact posterior under a learned prior,
without solving a game?

The report's reference posterior (``report --reference-cache``) is the true prior's draws per
window weighted by the observation model's likelihood. The exact posterior under any other
prior ``pi`` on the same windows is the same draws reweighted by ``pi(theta) / p(theta)``, ``p``
the true prior (the scenario's per-mode diagonal Gaussians, ``Scenario._mode_components``). So
for each prior (a model file's, or EM on a kept round's candidates after some iterations,
``empirical_prior --save-candidates``) this script gives, with no solve: the energy distance to
the reference, the error of the posterior mean against the truth, and the coverage of the truth
by the 50 % and 90 % highest-density regions, overall and per true mode; that is the ceiling
of any encoder trained against that prior (the report's row "exact under the learned prior",
which solves fresh draws of ``pi``; the two agree up to Monte Carlo error, see the output's
``reweighting_median_ess``). ::

    python research/exact_posterior_by_reweighting.py --dataset data/intersection.npz \\
        --reference runs/refcache/reference_<hash>.npz --windows 500 --is-windows 200 \\
        --models inference/checkpoints/intersection_eb_episodes.pt \\
        [--candidates runs/eb_cands/round0.npz --iterations 1 5 50] [--encoders]

``--encoders`` adds each model's amortized posterior (``--samples`` draws per window) on the
same windows: the report's "VAE" row of its importance-sampling table, also without a solve.
"""
from __future__ import annotations

import argparse
import math

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.empirical_bayes.empirical_prior import em_fit, latents_inside, load_candidates
from bayes_inverse.inference.latent_prior import shared_mixture_log_density
from bayes_inverse.inference.quality.posterior_metrics import energy_distance, hdr_rank
from bayes_inverse.inference.quality.report import reference_windows, report_windows
from result_output import emit


def true_log_density(scenario, theta_h: torch.Tensor) -> torch.Tensor:
    """The true prior's log density at hidden parameters ``(..., h)`` (its per-mode diagonal Gaussians)."""
    mean, std, log_w = (torch.as_tensor(a, dtype=torch.float64) for a in scenario._mode_components())
    return shared_mixture_log_density(theta_h, log_w, mean, std)


def identity_log_jacobian(model, z: torch.Tensor) -> torch.Tensor:
    """``log |d theta / d z|`` ``(...)`` of ``model``'s identity decoder at latents ``(..., h)``
    (``theta = low + span (tanh z + 1) / 2``: ``span (1 - tanh^2 z) / 2`` per entry)."""
    span = (model.box_high - model.box_low).double()
    return (torch.log(span / 2) + torch.log1p(-torch.tanh(z) ** 2)).sum(-1)


def learned_log_density(model, fit, theta_h: torch.Tensor) -> torch.Tensor:
    """Log density at hidden parameters of ``fit``'s latent mixture pushed through ``model``'s identity decoder."""
    z = latents_inside(model, theta_h)
    return shared_mixture_log_density(z, *fit) - identity_log_jacobian(model, z)


def figures(ed: torch.Tensor, err: torch.Tensor, ranks: torch.Tensor, modes: np.ndarray, mode_names) -> dict:
    """Per-window energy distances, mean errors and HDR ranks ``(B,)`` summarized: their means
    and the 50 % / 90 % coverage, overall and over the windows of each true mode."""
    def summ(m):
        return {"energy_distance_to_reference": float(ed[m].mean()), "mean_error": float(err[m].mean()),
                "coverage_50": float(100 * (ranks[m] < 0.5).double().mean()),
                "coverage_90": float(100 * (ranks[m] < 0.9).double().mean())}

    out = summ(torch.ones(len(ed), dtype=torch.bool))
    for k, name in enumerate(mode_names):
        m = torch.as_tensor(modes == k)
        if m.any():
            out[name] = {"windows": int(m.sum()), **summ(m)}
    return out


def posterior_quality(model, fit, ref_s, ref_w, truth, modes, mode_names) -> dict:
    """The exact posterior under ``fit`` by reweighting the reference: its figures (module docstring)."""
    logw = torch.log(ref_w.clamp(min=1e-300)) + learned_log_density(model, fit, ref_s) - true_log_density(model.scenario, ref_s)
    w = torch.softmax(torch.where(ref_w > 0, logw, torch.full_like(logw, -math.inf)), -1)
    mean = (w[..., None] * ref_s).sum(1)
    err = (mean - truth).norm(dim=-1)
    ranks = hdr_rank(ref_s, truth, weights=w)
    ed = energy_distance(ref_s, ref_w, ref_s, w)
    return {"reweighting_median_ess": float((1 / (w**2).sum(-1)).median()), **figures(ed, err, ranks, modes, mode_names)}


def encoder_quality(model, windows: torch.Tensor, ref_s, ref_w, truth, modes, mode_names, samples: int, seed: int,
                    before=None, theta_known=None) -> dict:
    """The amortized posterior's figures against the reference (as ``posterior_quality``;
    ``before``, ``theta_known``: the windows' start states and known parameters, for an encoder that takes them)."""
    from bayes_inverse.inference.belief import Belief

    post = Belief(model, samples).posterior_samples(windows.float(), generator=torch.Generator().manual_seed(seed),
                                                    before=before, theta_known=theta_known).double()
    err = (post.mean(1) - truth).norm(dim=-1)
    ranks = hdr_rank(post, truth)
    ed = energy_distance(ref_s, ref_w, post[:, :500])
    return figures(ed, err, ranks, modes, mode_names)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--reference", required=True, help="a reference file of report --reference-cache")
    ap.add_argument("--windows", type=int, default=500, help="the report's --windows that made the reference")
    ap.add_argument("--is-windows", type=int, default=40, help="the report's --is-windows that made the reference")
    ap.add_argument("--seed", type=int, default=0, help="the report's --seed that made the reference")
    ap.add_argument("--models", nargs="*", default=[], help="models (identity decoder, mixture prior) whose priors to rate")
    ap.add_argument("--candidates", default=None, help="a kept round (empirical_prior --save-candidates): rate EM's fits on it")
    ap.add_argument("--iterations", type=int, nargs="*", default=[1, 2, 5, 10, 20, 50])
    ap.add_argument("--encoders", action="store_true", help="also rate each model's amortized posterior")
    ap.add_argument("--samples", type=int, default=1000, help="amortized posterior draws per window (--encoders)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if not args.models:
        ap.error("--models needs at least one model (its latent space also maps --candidates' fits)")
    data = WindowDataset.load(args.dataset)
    rng, sub = report_windows(data, args.windows, args.seed)
    j = reference_windows(rng, len(sub), args.is_windows)
    with np.load(args.reference, allow_pickle=False) as f:
        ref_s, ref_w = torch.as_tensor(f["samples"]), torch.as_tensor(f["weights"])
    if len(ref_s) != len(j):
        raise ValueError(f"{args.reference} holds {len(ref_s)} windows, --windows/--is-windows/--seed give {len(j)}")
    models = {p: load_model(p) for p in args.models}
    sc = next(iter(models.values())).scenario
    truth = torch.as_tensor(sc.hidden(sub.theta[j]), dtype=torch.float64)
    modes = sub.modes[j]
    # the reference itself (the exact posterior under the true prior): its error and coverage of the truth
    ref_err = ((ref_w[..., None] * ref_s).sum(1) - truth).norm(dim=-1)
    true_fit_row = {"reweighting_median_ess": float((1 / (ref_w**2).sum(-1)).median()),
                    **figures(torch.zeros(len(j), dtype=torch.float64), ref_err, hdr_rank(ref_s, truth, weights=ref_w), modes,
                              sc.mode_names)}
    out = {"reference": args.reference, "windows": len(j), "reference_itself": true_fit_row, "priors": {}}
    for p, m in models.items():
        fit = (m.prior_log_weights.double(), m.prior_means.double(), m.prior_stds.double())
        out["priors"][p] = posterior_quality(m, fit, ref_s, ref_w, truth, modes, sc.mode_names)
        if args.encoders:
            out.setdefault("encoders", {})[p] = encoder_quality(m, torch.as_tensor(sub.windows[j]), ref_s, ref_w, truth, modes,
                                                                sc.mode_names, args.samples, args.seed, torch.as_tensor(sub.before[j]),
                                                                sc.known_parameters(torch.as_tensor(sub.theta[j])))
    if args.candidates:
        m = next(iter(models.values()))
        c = load_candidates(args.candidates)
        start = (c["start_log_weights"], c["start_means"], c["start_stds"])
        for it in [0, *args.iterations]:
            fit = start if it == 0 else em_fit(c["z"], c["log_r"], c["log_lik"], start, it, 1e-3)[0]
            out["priors"][f"{args.candidates} EM {it}"] = posterior_quality(m, fit, ref_s, ref_w, truth, modes, sc.mode_names)
    emit(out, args.out)


if __name__ == "__main__":
    main()
