"""Experiment (issue: inference quality): do adaptive stages and a pilot raise the effective
sample size of an empirical-Bayes round?

On highway windows (the test suite's small dataset: 12 episodes, seed 0; the identity decoder
with a two-component mixture prior, variance 0.1) one round of ``fit_empirical_prior`` from
the box's uniform proposal, per seed, in four settings: plain; the candidates in
``--stages`` adapted stages; a pilot of as many candidates scored by the open-loop prediction
(here the model's own, so the pilot is as good as a stage) before a plain round; both; and,
as the pilot's controls (it scores twice the candidates), plain and staged rounds of twice the
candidates. Reports
per setting the median over units of the effective sample size under the round's start prior
and under its fit, the median over seeds, and the ratio to the plain round in the same seed. ::

    python research/adaptive_stages.py [--seeds 5] [--out results/inference_empirical_prior/adaptive_stages.json]
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics

import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import generate_dataset
from bayes_inverse.inference.empirical_bayes.empirical_prior import EmpiricalPriorConfig, fit_empirical_prior
from bayes_inverse.inference.training.train import feature_statistics
from bayes_inverse.inference.vae import StructuredVAE, VAEConfig
from result_output import emit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--windows", type=int, default=16)
    ap.add_argument("--candidates", type=int, default=24)
    ap.add_argument("--stages", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    sc = make_scenario("highway")
    data, _ = generate_dataset(sc, episodes=12, train_episodes=10, seed=0, progress=False)
    train, _ = data.split()
    base = EmpiricalPriorConfig(windows=args.windows, candidates=args.candidates, rounds=1, iterations=20)
    double = dataclasses.replace(base, candidates=2 * args.candidates)  # a pilot scores as many again
    settings = {"plain": base, "stages": dataclasses.replace(base, adapt_stages=args.stages),
                "plain, twice the candidates": double,
                "stages, twice the candidates": dataclasses.replace(double, adapt_stages=2 * args.stages),
                "pilot": dataclasses.replace(base, pilot_candidates=args.candidates, pilot_stages=args.stages),
                "pilot and stages": dataclasses.replace(base, adapt_stages=args.stages, pilot_candidates=args.candidates,
                                                        pilot_stages=args.stages)}
    rows = {name: [] for name in settings}
    for seed in range(args.seeds):
        for name, cfg in settings.items():
            torch.manual_seed(0)
            model = StructuredVAE(sc, VAEConfig(latent_dim=1, decoder="identity", latent_prior="mixture", prior_components=2,
                                                likelihood_variance=0.1), *feature_statistics(data.windows))
            model.set_latent_prior(torch.log(torch.tensor([0.3, 0.7])), torch.tensor([[-0.8], [0.9]]), torch.tensor([[0.2], [0.3]]))
            r = fit_empirical_prior(model, train, cfg, torch.Generator().manual_seed(seed))["rounds"][0]
            rows[name].append({"seed": seed, "ess_at_start": r["median_effective_sample_size_at_start"],
                               "ess_at_fit": r["median_effective_sample_size"]})
    summary = {name: {"median_ess_at_start": statistics.median(x["ess_at_start"] for x in v),
                      "median_ess_at_fit": statistics.median(x["ess_at_fit"] for x in v),
                      "median_ratio_to_plain_at_start": statistics.median(
                          x["ess_at_start"] / p["ess_at_start"] for x, p in zip(v, rows["plain"]))}
               for name, v in rows.items()}
    emit({"windows": args.windows, "candidates": args.candidates, "stages": args.stages, "seeds": args.seeds,
          "summary": summary, "per_seed": rows}, args.out)


if __name__ == "__main__":
    main()
