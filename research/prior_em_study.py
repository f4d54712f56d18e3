"""Experiment (issue: inference quality): is the spread an empirical-Bayes fit gives a mode the
data's, or the Monte Carlo EM's?

EM on a round's fixed candidates (``empirical_prior --save-candidates DIR``) climbs the
importance-sampling estimate of the episodes' marginal likelihood, ``log mean_j pi(z_j)
p(y | z_j) / r(z_j)``. With a handful of effective candidates per episode that estimate is
noisy, and iterating to convergence fits the noise: a spread can shrink because the candidates
that happen to lie near a centre are few. This script reads one round's candidates (no solve)
and measures, per number of EM iterations from the round's start:

- the fitted prior in hidden-parameter units (per mode: weight, mean, standard deviation,
  from ``--samples`` decoded draws labelled by the scenario's modes), beside the true prior's;
- the estimate on the episodes the fit saw, and held out: two folds, EM on one half's
  candidates, the estimate on the other half's (independent candidates, so fitting their noise
  does not pay);
- the same with half the candidates per episode (how the spread moves with the Monte Carlo
  size: a spread the data set does not move, one the noise sets shrinks with fewer);
- the estimate under the true prior (fitted to its draws in the latent space) and under the
  converged fit with one mode's spread scaled (how flat the estimate is in that spread); with
  ``--scale-coordinates`` only those latent coordinates' spread (e.g. the straight goal's y). ::

    python research/prior_em_study.py --model inference/checkpoints/intersection_eb_episodes.pt \\
        --candidates runs/eb_cands_wide/round0.npz --out results/inference_empirical_prior/em_study.json

Several ``--candidates`` files are the shards of one round (``--shard``): their episodes are
pooled, and EM starts from the first file's start, as ``empirical_prior --from-candidates`` does.
"""
from __future__ import annotations

import argparse
import math

import numpy as np
import torch
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.empirical_bayes.empirical_prior import em_fit, latents_inside, mixture_of_samples
from bayes_inverse.inference.empirical_bayes.prior_candidates import pool_candidates
from bayes_inverse.inference.latent_prior import shared_mixture_log_density
from result_output import emit


def estimate(c: dict, fit) -> float:
    """The importance-sampling estimate of the mean log marginal likelihood per episode under ``fit``."""
    ok = torch.isfinite(c["log_lik"]) & torch.isfinite(c["log_r"])
    lw = torch.where(ok, c["log_lik"] - c["log_r"] + shared_mixture_log_density(c["z"], *fit), torch.full_like(c["log_r"], -math.inf))
    keep = ok.any(-1)
    return float((torch.logsumexp(lw[keep], -1) - math.log(c["z"].shape[1])).mean())


def pooled(model, paths: list[str]) -> dict:
    """The candidates of a round's shards, their episodes pooled (``pool_candidates``; the first
    file's start); an episode in two files is refused, not dropped."""
    c = pool_candidates(model, paths)
    if c["duplicate_units_dropped"]:
        raise ValueError(f"{paths}: {c['duplicate_units_dropped']} episodes are in more than one file "
                         "(shards of one round hold disjoint episodes)")
    return c


def take(c: dict, units=None, cands=None) -> dict:
    """A sub-round: some units (episodes), and/or the first ``cands`` candidates of each."""
    out = {k: c[k] for k in ("z", "log_r", "log_lik")}
    if units is not None:
        out = {k: v[units] for k, v in out.items()}
    if cands is not None:
        out = {k: v[:, :cands] for k, v in out.items()}
    return out


def summary(model, fit, n: int, seed: int) -> dict:
    """Per mode of the scenario: weight, mean and std of the hidden parameters under ``fit``."""
    sc = model.scenario
    g = torch.Generator().manual_seed(seed)
    lw, m, s = fit
    comp = torch.multinomial(lw.exp(), n, replacement=True, generator=g)
    z = m[comp] + s[comp] * torch.randn(n, m.shape[1], generator=g, dtype=torch.float64)
    with torch.no_grad():
        hidden = model.decode(z.to(model.box_low.dtype)).double()
    theta, _ = sc.sample_parameters(np.random.default_rng(seed), n)
    modes = sc.mode_of(sc.with_hidden(torch.as_tensor(theta, dtype=torch.float64), hidden).numpy())
    out = {}
    for k, name in enumerate(sc.mode_names):
        sel = hidden[torch.as_tensor(modes == k)]
        out[name] = {"weight": float((modes == k).mean()), "mean": sel.mean(0).tolist() if len(sel) else None,
                     "std": sel.std(0).tolist() if len(sel) > 1 else None}
    return out


def mode_of_component(model, fit, k: int) -> str:
    """The scenario's mode of component ``k``'s centre."""
    sc = model.scenario
    with torch.no_grad():
        hidden = model.decode(fit[1][k:k + 1].to(model.box_low.dtype)).double()
    theta, _ = sc.sample_parameters(np.random.default_rng(0), 1)
    return sc.mode_names[int(sc.mode_of(sc.with_hidden(torch.as_tensor(theta, dtype=torch.float64), hidden).numpy())[0])]


def true_prior(model, n: int, seed: int) -> tuple[dict, tuple]:
    """The scenario's true prior: its summary and a mixture fitted to its draws in ``model``'s latent space."""
    sc = model.scenario
    theta, modes = sc.sample_parameters(np.random.default_rng(seed), n)
    hidden = np.asarray(sc.hidden(theta))
    summ = {name: {"weight": float((modes == k).mean()), "mean": hidden[modes == k].mean(0).tolist(),
                   "std": hidden[modes == k].std(0).tolist()} for k, name in enumerate(sc.mode_names)}
    z = latents_inside(model, torch.as_tensor(hidden))
    return summ, mixture_of_samples(z, len(model.prior_log_weights), generator=torch.Generator().manual_seed(seed))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="a model of the scenario with the fit's latent space (identity decoder)")
    ap.add_argument("--candidates", required=True, nargs="+",
                    help="a round's candidates (empirical_prior --save-candidates); several: its shards, pooled")
    ap.add_argument("--iterations", type=int, nargs="+", default=[0, 1, 2, 3, 5, 10, 20, 50, 100])
    ap.add_argument("--scales", type=float, nargs="+", default=[0.5, 1.0, 1.5, 2.0, 3.0, 4.0])
    ap.add_argument("--scale-coordinates", type=int, nargs="+", default=None,
                    help="the spread profile scales these latent coordinates' stds only (default: every one)")
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--std-floor", type=float, default=1e-3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    model = load_model(args.model)
    c = pooled(model, args.candidates)
    h = c["z"].shape[-1]
    coords = list(range(h)) if args.scale_coordinates is None else args.scale_coordinates
    if not coords or any(not 0 <= j < h for j in coords) or len(set(coords)) != len(coords):
        raise SystemExit(f"--scale-coordinates: distinct latent coordinates in 0..{h - 1}, got {args.scale_coordinates}")
    start = c["start"]
    n, s, _ = c["z"].shape
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(args.seed))
    folds = (perm[: n // 2], perm[n // 2:])
    lw_is = torch.where(torch.isfinite(c["log_lik"]), c["log_lik"] - c["log_r"] + shared_mixture_log_density(c["z"], *start),
                        torch.full_like(c["log_r"], -math.inf))
    ess = 1.0 / (torch.softmax(lw_is, -1) ** 2).sum(-1)
    out = {"candidates": args.candidates, "episodes": n, "candidates_per_episode": s,
           "median_ess_under_start": float(ess[torch.isfinite(ess)].median()), "by_iterations": []}
    true_summ, true_fit = true_prior(model, args.samples, args.seed)
    out["true_prior"] = {"summary": true_summ, "estimate": estimate(c, true_fit)}
    for it in args.iterations:
        fit = start if it == 0 else em_fit(c["z"], c["log_r"], c["log_lik"], start, it, args.std_floor)[0]
        held = []
        for a, b in (folds, folds[::-1]):
            fa = start if it == 0 else em_fit(*take(c, a).values(), start, it, args.std_floor)[0]
            held.append(estimate(take(c, b), fa))
        half = start if it == 0 else em_fit(*take(c, cands=s // 2).values(), start, it, args.std_floor)[0]
        out["by_iterations"].append({"iterations": it, "estimate": estimate(c, fit), "held_out_estimate": float(np.mean(held)),
                                     "prior": summary(model, fit, args.samples, args.seed),
                                     "half_candidates_prior": summary(model, half, args.samples, args.seed)})
    # how flat the estimate is in each component's spread around the converged fit: in sample,
    # and held out (each fold's converged fit, scaled, on the other fold)
    it = max(args.iterations)
    conv = em_fit(c["z"], c["log_r"], c["log_lik"], start, it, args.std_floor)[0]
    fold_fits = [em_fit(*take(c, a).values(), start, it, args.std_floor)[0] for a in folds]

    def scaled(fit, k, factor):
        std = fit[2].clone()
        std[k, coords] = std[k, coords] * factor
        return fit[0], fit[1], std

    out["scale_coordinates"] = coords
    out["spread_profile"] = [
        {"component": k, "mode": mode_of_component(model, conv, k), "scale": f, "estimate": estimate(c, scaled(conv, k, f)),
         "held_out_estimate": float(np.mean([estimate(take(c, folds[1 - i]), scaled(fold_fits[i], k, f)) for i in (0, 1)]))}
        for k in range(len(conv[0])) for f in args.scales]
    emit(out, args.out)


if __name__ == "__main__":
    main()
