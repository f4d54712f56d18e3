"""Does a Gauss-Newton search from a fit's heaviest candidates reach each episode's likelihood peak?

For a kept candidate file of a fit on episodes (``empirical_prior --save-candidates`` with
``--episode-windows``) and the prior its candidates are weighed under: from each unit's heaviest
candidate, ``--iterations`` damped Gauss-Newton steps (``prior_newton.newton_adapter``, one step
per call, each kept only where it raises the unit's log-likelihood) on the unit's **noiseless**
windows. After each step: each unit's log-likelihood minus its truth's on those windows, and the
mean absolute error of its point against the truth (hidden units). A search that reaches the
peak ends near 0 nats where the replay reproduces the episode (the truth is then the peak) and
above 0 where it does not. ``iterations x units x windows x (2 h + 2)`` rollouts (``h + 2``
with ``--differences forward``).

    python research/newton_search_vs_truth.py --dataset data/intersection4.npz \
        --model runs/eb4_cl/r123.pt --prior runs/eb4_cl/r123.fit.json \
        --candidates runs/eb4_r4p/players_product/round0.npz [--iterations 6] [--differences forward] [--out <json>]
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.empirical_bayes.prior_candidates import load_candidates
from bayes_inverse.inference.empirical_bayes.prior_em import candidate_log_weights
from bayes_inverse.inference.empirical_bayes.prior_newton import DIFFERENCES, episode_residuals, model_newton_adapter
from bayes_inverse.inference.empirical_bayes.prior_proposals import latents_inside
from fit_candidates_vs_truth import prior_of
from result_output import emit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--model", required=True, help="the fit's model (its decoder, observation model and scenario)")
    ap.add_argument("--prior", required=True, help="the prior the candidates are weighed under (record or model)")
    ap.add_argument("--candidates", required=True)
    ap.add_argument("--iterations", type=int, default=6)
    ap.add_argument("--differences", choices=DIFFERENCES, default="central", help="the Jacobian's finite differences")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    sc, mc = model.scenario, model.config
    train, _ = WindowDataset.load(args.dataset).split()
    c = load_candidates(args.candidates)
    if c["prediction"] != mc.prediction:
        raise SystemExit(f"{args.candidates}: log-likelihoods of the {c['prediction']} prediction, the model's is {mc.prediction}")
    fit = prior_of(args.prior, model)
    if fit is None:
        raise SystemExit("--prior: a fit's record or model (its heaviest candidates are under that prior), not box")
    rows = np.asarray(c["rows"])
    N, P = rows.shape
    sub = train.subset(rows.reshape(-1))
    windows, before = (torch.as_tensor(a, dtype=torch.float64) for a in (sub.windows, sub.before))
    known = sc.known_parameters(torch.as_tensor(sub.theta, dtype=torch.float64))

    unit_residuals = episode_residuals(model, windows, before, known, P)

    def unit_log_lik(z):  # (N, h) -> (N,)
        err, ok = unit_residuals(z[:, None])
        ll = -model.negative_log_likelihood(err[:, 0]).double().sum(1)
        return torch.where(ok[:, 0], ll, torch.full_like(ll, -float("inf")))

    step = model_newton_adapter(model, unit_residuals, fit, 1.0, 1e-3, iterations=1, differences=args.differences)
    truth = torch.as_tensor(sc.hidden(train.theta[rows[:, 0]]), dtype=torch.float64)
    ll_truth = unit_log_lik(latents_inside(model, truth))
    lw = candidate_log_weights(c["z"].double(), c["log_r"], c["log_lik"], fit)
    z = c["z"].double()[torch.arange(N), lw.argmax(-1)]
    std = torch.full_like(z, 0.1)
    ll = unit_log_lik(z)
    trace = []
    for it in range(args.iterations + 1):
        with torch.no_grad():
            err = (model.decode(z.to(model.box_low.dtype)).double() - truth).abs().mean(-1)
        trace.append({"step": it, "log_likelihood_minus_truth": (ll - ll_truth).tolist(),
                      "median_log_likelihood_minus_truth": float((ll - ll_truth).median()),
                      "mean_abs_error": float(err.mean())})
        if it == args.iterations:
            break
        z_new, std_new = step(z, std)
        ll_new = unit_log_lik(z_new)
        better = ll_new > ll
        z = torch.where(better[:, None], z_new, z)
        std = torch.where(better[:, None], std_new, std)
        ll = torch.where(better, ll_new, ll)
    emit({"candidates": args.candidates, "prior": args.prior, "units": N, "windows_per_unit": P,
          "differences": args.differences, "trace": trace}, args.out)


if __name__ == "__main__":
    main()
