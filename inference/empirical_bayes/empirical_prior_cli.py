"""The command line of the empirical-Bayes fit (``inference/empirical_prior.py``): a fit from a
dataset's training windows, or a refit of kept candidates without solving, written as a model
file (the fitted prior, an untrained encoder) and its record (``.fit.json``).

    python -m bayes_inverse.inference.empirical_bayes --dataset data/intersection.npz \\
        --out runs/intersection_eb/prior.pt [--windows 300] [--candidates 300] [--rounds 3]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import WindowDataset

from ..checkpoints import load_model, save_model
from ..vae import PREDICTIONS, StructuredVAE, default_config
from .empirical_prior import ADAPT_METHODS, PRIOR_FACTORS, EmpiricalPriorConfig, fit_empirical_prior, prior_factors_of
from .prior_candidates import refit_from_candidates
from .prior_newton import DIFFERENCES
from .prior_proposals import ADAPT_BLOCKS, EPISODE_PROPOSALS
from .prior_starts import init_from_record, mixture_init_from


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Fit an empirical-Bayes mixture prior to a dataset's training windows.")
    d = {f.name: f.default for f in dataclasses.fields(EmpiricalPriorConfig)}
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", required=True, help="model file to write (untrained encoder, fitted prior)")
    ap.add_argument("--components", type=int, default=2)
    for name in ("windows", "candidates", "rounds", "iterations"):
        ap.add_argument(f"--{name}", type=int, default=d[name])
    for name in ("widen", "defensive"):
        ap.add_argument(f"--{name}", type=float, default=d[name])
    ap.add_argument("--likelihood-variance", type=float, default=0.0, help="observation model variance (0: the VAE default)")
    ap.add_argument("--prediction-horizon", type=int, default=0, help="horizon of the decoder's game (0: the VAE default)")
    ap.add_argument("--prediction", choices=PREDICTIONS, default="open_loop",
                    help="the observation model's prediction of a window (VAEConfig.prediction; closed_loop: the "
                         "receding-horizon play the windows come from, W solves per candidate and window; "
                         "closed_loop_braking: the same, a rollout whose failed re-plans braked counting too)")
    ap.add_argument("--outlier-share", type=float, default=0.0,
                    help="robust observation model: the share of windows explained by a broad component about the "
                         "prediction (VAEConfig.outlier_share; 0: the Gaussian alone)")
    ap.add_argument("--outlier-variance", type=float, default=1.0, help="the broad component's variance, normalized units")
    ap.add_argument("--init-prior", default=None,
                    help="a model file whose prior starts the fit: its mixture (continue a fit), or for any other prior "
                         "(e.g. a trained VAE of the scenario) a mixture fitted to its prior samples; or a fit's "
                         "record (.json, e.g. a committed results/ file): its prior")
    ap.add_argument("--proposal-model", default=None,
                    help="a trained model of the scenario whose amortized posterior proposes most candidates (many hidden "
                         "parameters: the 4-player scenario)")
    ap.add_argument("--proposal-share", type=float, default=d["proposal_share"])
    ap.add_argument("--proposal-widen", type=float, default=d["proposal_widen"],
                    help="the proposal model's posterior stds times this")
    ap.add_argument("--episode-proposal", choices=EPISODE_PROPOSALS, default=d["episode_proposal"],
                    help="with --proposal-model and --episode-windows: an episode's proposal from its windows' posteriors, "
                         "its narrowest window's or their product")
    ap.add_argument("--save-candidates", default=None,
                    help="folder keeping each round's candidates and log-likelihoods (round<r>.npz), to study EM on them")
    ap.add_argument("--min-start", type=int, default=d["min_start"],
                    help="fit on the training windows starting at this step or later only (every episode has the same "
                         "window starts, so the choice does not depend on the parameters; late windows carry most of "
                         "the information on goals the human stops at)")
    ap.add_argument("--noisy-windows", action="store_true",
                    help="fit to the windows with the observation model's noise added (a consistent fit of the prior "
                         "to nearly noiseless windows; EmpiricalPriorConfig.noisy_windows)")
    ap.add_argument("--episode-windows", type=int, default=d["episode_windows"],
                    help="pool this many windows of each training episode (one human, one parameter vector; the "
                         "candidates of an episode weighed by all of them); --windows then counts episodes per round. "
                         "0: every window on its own")
    ap.add_argument("--from-candidates", nargs="+", default=None,
                    help="no solves: EM (--iterations, from the rounds' start) on kept rounds' candidates "
                         "(--save-candidates; several files: shards of a round run as separate processes, pooled, "
                         "repeated units dropped, EM started from the first file's start)")
    ap.add_argument("--merge-repeated", action="store_true",
                    help="with --from-candidates: a unit several files hold (e.g. two rounds over the same episodes) "
                         "keeps all their candidates (each under its own proposal) instead of the first file's; refused where "
                         "the files scored it on other windows (--noisy-windows rounds: another noise draw each)")
    ap.add_argument("--adapt-stages", type=int, default=d["adapt_stages"],
                    help="draw each round's candidates in this many stages, each unit's later ones from a Gaussian "
                         "adapted to its candidates so far (sharp posteriors in many dimensions: the 4-player scenario)")
    ap.add_argument("--adapt-shrink", type=float, default=d["adapt_shrink"],
                    help="an adapted stage's stds are at least this times the unit's previous ones")
    ap.add_argument("--adapt-blocks", choices=ADAPT_BLOCKS, default=d["adapt_blocks"],
                    help="adapt each player's hidden parameters to its own features' part of the likelihood (players), "
                         "or all of them to the whole likelihood (joint)")
    ap.add_argument("--adapt-method", choices=ADAPT_METHODS, default=d["adapt_method"],
                    help="make a later stage's Gaussians from the weighted moments of the candidates so far (moments) "
                         "or by a Gauss-Newton step from each unit's best candidate, with finite differences through "
                         "the prediction (gauss_newton: 2 h + 1 more predictions per window and stage, h + 1 with forward "
                         "differences)")
    ap.add_argument("--newton-iterations", type=int, default=d["newton_iterations"],
                    help="with --adapt-method gauss_newton: steps per adaptation, each kept where it improves the "
                         "unit's best point (search points, not candidates)")
    ap.add_argument("--newton-differences", choices=DIFFERENCES, default=d["newton_differences"],
                    help="with --adapt-method gauss_newton: the Jacobian by central (2 h + 1 predictions per window and "
                         "step) or forward differences (h + 1)")
    ap.add_argument("--prior-factors", choices=PRIOR_FACTORS, default=d["prior_factors"],
                    help="the prior's structure: K free components (joint), or a product over the players of per-player "
                         "mixtures of C modes each, K = C^players (players; for players drawn independently)")
    ap.add_argument("--stage-density", choices=("mixture", "own"), default=d["stage_density"],
                    help="weigh staged candidates by the stages' mixture (lower variance, consistent) or each by its "
                         "own stage's proposal (unbiased)")
    ap.add_argument("--pilot-candidates", type=int, default=d["pilot_candidates"],
                    help="per unit, score this many pilot candidates by --pilot-prediction (cheaper) and start the "
                         "round's stages from the Gaussian adapted to them (0: no pilot)")
    ap.add_argument("--pilot-stages", type=int, default=d["pilot_stages"], help="the pilot's adapted stages")
    ap.add_argument("--pilot-prediction", choices=PREDICTIONS, default=d["pilot_prediction"])
    ap.add_argument("--shard", type=int, nargs=2, default=(0, 1), metavar=("I", "N"),
                    help="fit the I-th of N disjoint parts of the units (same --seed in every part; pool the parts' "
                         "--save-candidates with --from-candidates)")
    ap.add_argument("--skip-units", type=int, default=d["skip_units"],
                    help="skip this many of the part's units before round 0 (the units an earlier fit with the same "
                         "--seed, --shard and --windows did not reach)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from ..training.train import feature_statistics

    raw = WindowDataset.load(args.dataset)
    sc = make_scenario(raw.config["scenario"])
    sc.check_config(raw.config, what=f"dataset {args.dataset}")
    train_set, _ = raw.split()
    vcfg = dataclasses.replace(default_config(sc), decoder="identity", latent_prior="mixture", latent_dim=sc.hidden_dim,
                               prior_components=args.components)
    if args.likelihood_variance:
        vcfg = dataclasses.replace(vcfg, likelihood_variance=args.likelihood_variance)
    if args.prediction_horizon:
        vcfg = dataclasses.replace(vcfg, prediction_horizon=args.prediction_horizon)
    vcfg = dataclasses.replace(vcfg, prediction=args.prediction, outlier_share=args.outlier_share,
                               outlier_variance=args.outlier_variance)
    torch.manual_seed(args.seed)
    model = StructuredVAE(sc, vcfg, *feature_statistics(train_set.windows))
    cfg = EmpiricalPriorConfig(**{k: getattr(args, k) for k in ("windows", "candidates", "rounds", "iterations", "widen", "defensive",
                                                                 "proposal_share", "proposal_widen", "episode_proposal", "min_start", "episode_windows",
                                                                 "adapt_stages", "adapt_shrink", "adapt_blocks", "adapt_method", "newton_iterations", "newton_differences", "prior_factors", "stage_density", "pilot_candidates",
                                                                 "pilot_stages", "pilot_prediction")},
                               noisy_windows=args.noisy_windows, shard=tuple(args.shard), skip_units=args.skip_units)
    t0 = time.perf_counter()
    if args.from_candidates:
        if args.init_prior is not None or tuple(args.shard) != (0, 1):
            raise SystemExit("--from-candidates refits from the candidate files' own start on all their units: "
                             "--init-prior and --shard do not apply")
        record = refit_from_candidates(model, args.from_candidates, args.iterations, cfg.std_floor, args.merge_repeated,
                                       prior_factors_of(model, cfg.prior_factors))
    else:
        init = None
        if args.init_prior is not None and args.init_prior.endswith(".json"):
            init = init_from_record(args.init_prior, args.components, model.config.latent_dim)
        elif args.init_prior is not None:
            init = mixture_init_from(load_model(args.init_prior, sc), model, args.components,
                                     generator=torch.Generator().manual_seed(args.seed))
        prop = load_model(args.proposal_model, sc) if args.proposal_model else None
        record = fit_empirical_prior(model, train_set, cfg, torch.Generator().manual_seed(args.seed), init=init, proposal=prop,
                                     candidates_out=args.save_candidates)
    record["init_prior"], record["proposal_model"] = args.init_prior, args.proposal_model
    record["seconds"] = time.perf_counter() - t0
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_model(model, out, extra={"empirical_prior": record})
    (out.with_suffix(".fit.json")).write_text(json.dumps(record, indent=1))
    print(json.dumps({"model": str(out), "seconds": record["seconds"], "prior": record["prior"]}))


if __name__ == "__main__":
    main()
