"""Experiment (issue: inference quality): which prior does the VAE's observation model favour?

The VAE learns its prior by maximizing the marginal likelihood of the windows under its own
observation model (the open-loop equilibrium of the prediction game, Gaussian with variance
``likelihood_variance``). The data come from a closed-loop receding-horizon game, so that
observation model is misspecified, and the prior that maximizes the windows' marginal
likelihood under it need not be the true one. This script measures that ceiling directly, with
no network in the loop (for the two-mode scenarios: the intersection, the highway, the merge):

1. ``n`` held-out windows; per window ``S`` candidates of the hidden parameters drawn from a
   proposal ``r``: each mode's true Gaussian, its standard deviation times ``--widen``, equal
   shares; ``log p(y | theta)`` of every candidate by one batched solve each
   (``refinement.log_likelihood``: the model's prediction horizon and variance).
2. The marginal log-likelihood of the windows under any mixture prior ``pi`` of diagonal
   Gaussians follows by importance sampling, ``log p_pi(y_n) ~ log mean_j pi(theta_nj) /
   r(theta_nj) p(y_n | theta_nj)``, without another solve. The script fits ``pi`` (mode weights,
   means, standard deviations) by EM on that estimate, starting at the true prior.
3. It prints the fitted prior beside the true one, and the held-out mean log-likelihood per
   window under the true prior, the fitted one and (``--model``'s own) learned prior (decoded
   ``z ~ N(0, I)``, another ``S`` solves per window).

``--profile`` adds how sharply the windows pin each of the true prior's numbers: the change in
the held-out mean log-likelihood per window (the same candidates, so no further solve) when one
mode's mean moves along one coordinate by ``c`` of that mode's true standard deviations, when
one mode's standard deviations are scaled, and when the first mode's weight changes. A flat
profile is a prior number that unlabeled windows cannot recover, whatever the training.

If the fitted prior is close to the truth, a VAE that fitted the data perfectly would recover
the true prior, and the distance of the learned prior is the training's; if it is far, the
observation model itself sets the learned prior's bias. ``--compare M1 M2 ...`` adds other
models' learned priors on the same windows (trained variants; the first ``--model`` sets the
observation model of steps 1-2); ``--no-fit`` skips steps 1-2 (the learned priors only).

    python research/prior_ceiling.py --model inference/checkpoints/intersection_bounded.pt \
        --dataset data/intersection.npz [--windows 300] [--candidates 400] [--widen 3]

Result (2026-12-17, ``docs/research-log/prior-ceiling.md``): on the intersection the observation model's best
two-mode prior is close to the truth (means within 0.003 / 0.02, weights the windows' mode
share), and the VAE's learned prior explains the held-out windows 0.16 nats per window worse
than the true prior does: the training, not the observation model, sets the prior's distance.
``--profile`` (2026-12-17): every intersection mean is pinned but the straight goal's y, whose
profile is flat and leans below the truth; the highway's windows favour modes of 0.4 m/s (truth
1.0) at the shipped likelihood variance 0.5, and near-true widths at 0.1.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.empirical_bayes.empirical_prior import em_fit as fit_prior
from bayes_inverse.inference.latent_prior import shared_mixture_log_density
from bayes_inverse.inference.refinement import log_likelihood

Tensor = torch.Tensor


def true_prior(scenario) -> tuple[Tensor, Tensor, Tensor]:
    """The scenario's true prior as ``(log weights (K,), means (K, h), stds (K, h))``, estimated
    from 200,000 draws of ``sample_parameters`` labelled by ``mode_of`` (no scenario exposes its
    table in one form; the draws' moments are the table's up to clamping and sampling error)."""
    theta, modes = scenario.sample_parameters(np.random.default_rng(12345), 200_000)
    hid = np.asarray(scenario.hidden(theta), dtype=np.float64)
    K = len(scenario.mode_names)
    w = np.array([(modes == k).mean() for k in range(K)])
    mean = np.stack([hid[modes == k].mean(0) for k in range(K)])
    std = np.stack([hid[modes == k].std(0) for k in range(K)])
    return torch.as_tensor(np.log(w)), torch.as_tensor(mean), torch.as_tensor(std)


def widened_candidates(truth: tuple[Tensor, Tensor, Tensor], N: int, S: int, widen: float,
                       generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """``S`` candidates per window for ``N`` windows ``(N, S, h)`` from the proposal: each mode of
    ``truth`` (``true_prior``) with its standard deviations times ``widen``, equal shares (the
    candidates alternate between the modes), and their log proposal density ``(N, S)``."""
    K, h = truth[1].shape
    prop = (torch.full((K,), -math.log(K), dtype=torch.float64), truth[1], widen * truth[2])
    k_of = torch.arange(S) % K
    cand = prop[1][k_of] + prop[2][k_of] * torch.randn(N, S, h, generator=generator, dtype=torch.float64)
    return cand, shared_mixture_log_density(cand, *prop)


def marginal(cand: Tensor, log_r: Tensor, log_lik: Tensor, prior: tuple[Tensor, Tensor, Tensor]) -> Tensor:
    """Per-window IS estimate of ``log p_pi(y)`` ``(N,)``."""
    log_pi = shared_mixture_log_density(cand, *prior)
    return torch.logsumexp(log_pi - log_r + log_lik, -1) - math.log(cand.shape[1])


#: the perturbations of ``--profile``: mean shifts in true standard deviations, std factors, first-mode weights
PROFILE_SHIFTS = (-2.0, -1.0, -0.5, 0.5, 1.0, 2.0)
PROFILE_STD_FACTORS = (0.5, 0.75, 1.5, 2.0)
PROFILE_WEIGHTS = (0.3, 0.4, 0.45, 0.55, 0.6, 0.7)


def likelihood_profile(cand: Tensor, log_r: Tensor, log_lik: Tensor, prior: tuple[Tensor, Tensor, Tensor],
                       modes: list[str]) -> dict:
    """The change of the mean log-likelihood per window from ``prior``'s under each one-number
    perturbation of it (module docstring, ``--profile``), with the perturbation's size."""
    base = float(marginal(cand, log_r, log_lik, prior).mean())
    log_w, mean, std = prior
    K, h = mean.shape
    delta = lambda p: float(marginal(cand, log_r, log_lik, p).mean()) - base  # noqa: E731
    out = {"base_mean_log_likelihood_per_window": base, "mean_shift": {}, "std_factor": {}, "first_mode_weight": {}}
    for k in range(K):
        out["mean_shift"][modes[k]] = {}
        for i in range(h):
            row = {}
            for c in PROFILE_SHIFTS:
                m = mean.clone()
                m[k, i] += c * std[k, i]
                row[f"{c:+g} std ({float(c * std[k, i]):+.4g})"] = delta((log_w, m, std))
            out["mean_shift"][modes[k]][f"coordinate {i}"] = row
        row = {}
        for f in PROFILE_STD_FACTORS:
            sd = std.clone()
            sd[k] *= f
            row[f"x{f:g}"] = delta((log_w, mean, sd))
        out["std_factor"][modes[k]] = row
    if K == 2:
        for w0 in PROFILE_WEIGHTS:
            out["first_mode_weight"][f"{w0:g}"] = delta((torch.log(torch.tensor([w0, 1 - w0], dtype=log_w.dtype)), mean, std))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--windows", type=int, default=300)
    ap.add_argument("--candidates", type=int, default=400)
    ap.add_argument("--widen", type=float, default=3.0)
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--std-floor", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--compare", nargs="*", default=[], help="more model files whose learned priors to score on the same windows")
    ap.add_argument("--no-fit", action="store_true", help="score the learned priors only (no true-prior candidates, no fit)")
    ap.add_argument("--profile", action="store_true", help="also the log-likelihood's change under one-number perturbations of the true prior")
    ap.add_argument("--out", default=None, help="write the result as JSON here")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = load_model(args.model)
    sc = model.scenario
    data = WindowDataset.load(args.dataset)
    sc.check_config(data.config, what=f"dataset {args.dataset}")
    _, val = data.split()
    rng = np.random.default_rng(args.seed)
    idx = np.sort(rng.choice(len(val), min(args.windows, len(val)), replace=False))
    sub = val.subset(idx)
    N, S = len(idx), args.candidates
    truth = true_prior(sc)
    K, h = truth[1].shape
    cand, log_r = widened_candidates(truth, N, S, args.widen, torch.Generator().manual_seed(args.seed))
    w = torch.as_tensor(sub.windows)
    before = torch.as_tensor(sub.before, dtype=torch.float64)
    known = sc.known_parameters(torch.as_tensor(sub.theta, dtype=torch.float64))

    def learned(path: str) -> dict:
        """Mean held-out log-likelihood per window under a model's learned prior (decoded
        ``z ~ N(0, I)``, ``S`` draws per window: its own samples, so no density is needed),
        observed through ``model``'s observation model, and its prior's mode weights."""
        m = load_model(path, sc)
        gm = torch.Generator().manual_seed(args.seed + 7)
        with torch.no_grad():
            lp = m.decode(m.draw_prior_latents(gm, N, S)).double()
        ll = log_likelihood(model, lp, w, before, known)
        full = sc.with_hidden(known[:, None].expand(N, S, -1), lp)
        modes = sc.mode_of(full.reshape(N * S, -1).numpy())
        return {"mean_log_likelihood_per_window": float((torch.logsumexp(ll, -1) - math.log(S)).mean()),
                "prior_weights": [float((modes == k).mean()) for k in range(K)]}

    if args.no_fit:
        _emit({"model": args.model, "dataset": args.dataset, "windows": N, "candidates": S,
               "learned_priors": {p: learned(p) for p in [args.model, *args.compare]}}, args.out)
        return
    t0 = time.perf_counter()
    log_lik = log_likelihood(model, cand, w, before, known)
    t_prop = time.perf_counter() - t0
    fitted, trace = fit_prior(cand, log_r, log_lik, truth, args.iterations, args.std_floor)
    results = {
        "model": args.model, "dataset": args.dataset, "windows": N, "candidates": S, "widen": args.widen,
        "seconds_first_solves": t_prop, "converged_percent": float(100 * torch.isfinite(log_lik).double().mean()),
        "modes": list(sc.mode_names),
        "true_prior": {"weights": truth[0].exp().tolist(), "means": truth[1].tolist(), "stds": truth[2].tolist()},
        "fitted_prior": {"weights": fitted[0].exp().tolist(), "means": fitted[1].tolist(), "stds": fitted[2].tolist()},
        "window_mode_share": [float((sub.modes == k).mean()) for k in range(K)],
        "mean_log_likelihood_per_window": {"true prior": float(marginal(cand, log_r, log_lik, truth).mean()),
                                           "fitted prior": trace[-1],
                                           "learned prior (the model's)": learned(args.model)["mean_log_likelihood_per_window"]},
        "em_trace": trace[:: max(1, len(trace) // 10)],
        "learned_priors": {p: learned(p) for p in args.compare},
    }
    if args.profile:
        results["profile"] = likelihood_profile(cand, log_r, log_lik, truth, list(sc.mode_names))
    # the same, per group of windows: does the likelihood favour another prior where windows are informative?
    groups = sc.window_groups(np.asarray(sub.start), np.asarray(sub.theta))
    results["groups"] = {}
    for name, mask in groups.items():
        m = torch.as_tensor(mask)
        if int(m.sum()) < 20:
            continue
        f, tr = fit_prior(cand[m], log_r[m], log_lik[m], truth, args.iterations, args.std_floor)
        results["groups"][name] = {"windows": int(m.sum()), "fitted_weights": f[0].exp().tolist(), "fitted_means": f[1].tolist(),
                                   "fitted_stds": f[2].tolist(), "window_mode_share": [float((sub.modes[mask] == k).mean()) for k in range(K)],
                                   "gain_over_true_prior": tr[-1] - float(marginal(cand[m], log_r[m], log_lik[m], truth).mean())}
    _emit(results, args.out)


def _emit(results: dict, out: str | None) -> None:
    """Print the result as JSON, and write it to ``out`` if given."""
    text = json.dumps(results, indent=1)
    if out:
        Path(out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
