"""Experiment (issue: inference quality): whose miscalibration is it, the encoder's, the prior's
or the observation model's?

``calibration_noisy_windows.py`` rates a model's amortized posterior on the report's held-out
windows with the model's own noise added, where an exact posterior of a right model is
calibrated. Where it under-covers, three things can be at fault: the encoder (amortization),
the learned prior, or the observation model (its prediction at the truth is not the data's
window: misspecification). This script separates them on the same noisy windows by rating
three posteriors of each window:

- ``amortized``: the encoder's posterior (``Belief``, ``--samples`` draws);
- ``learned_prior_exact``: the model's exact posterior under its *learned* prior, by importance
  sampling with the encoder as proposal (``refinement.refine_posterior``, ``--proposals`` solves
  per window): the encoder's error removed, the prior's and the likelihood's kept;
- ``true_prior_exact``: the scenario's *true* prior times the model's observation model
  (``reference_posterior.importance_posterior`` by modes, the report's reference,
  ``--reference-draws`` solves per window): the prior's error removed too, the likelihood's kept.

If the last one under-covers, no prior or encoder of this observation model can be calibrated
on these windows. ``--simulations`` (kept sleep simulations, ``forward_kl --save-simulations``;
the first ``--rated`` of the rows the encoder's training held out, as ``sleep_calibration.py``)
rates the first two on the model's own windows instead, where the learned prior's exact
posterior is calibrated by construction: the control for the importance posteriors' few
effective samples (the true prior is not these windows' prior, so it is not rated there).
``--fresh-truth`` keeps the rated windows' start states and known parameters but draws each
window's hidden parameters afresh from the scenario's true prior and its window from the
model's prediction at them, plus the model's noise: windows from the model whose prior is the
true one, where the true-prior exact posterior is calibrated by construction. Against the data's
windows (whose start states come from the same episode as their truth, and so depend on it), it
tells the true prior's estimator apart from what the pairing of truth and start state does.
``--posteriors`` picks which of the three to rate. Per posterior: the mean error and the 50 % / 90 % coverage of the truth, overall,
per true mode and per informativeness group; and each importance posterior's median effective
sample size. The windows are the report's (``report --windows --seed``); the rated ones are the
stream's next draw (``reference_windows``, as the report's reference windows); the noise is
``calibration_noisy_windows.py``'s first draw. ::

    python research/calibration_noisy_reference.py --dataset data/intersection4.npz \\
        --model inference/checkpoints/intersection4_eb_closed_loop.pt --windows 300 --rated 150
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.belief import Belief
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.quality.posterior_metrics import mode_mass
from bayes_inverse.inference.quality.reference_posterior import importance_posterior, reference_windows, report_windows
from bayes_inverse.inference.quality.report import informativeness
from bayes_inverse.inference.refinement import RefinementConfig, refine_posterior
from bayes_inverse.inference.training.forward_kl import _noisy_windows, sleep_validation_rows
from bayes_inverse.inference.training.sleep_simulations import load_simulations
from calibration_noisy_windows import rate_samples
from result_output import emit

POSTERIORS = ("amortized", "learned_prior_exact", "true_prior_exact")


def simulated_windows(model, data: WindowDataset, paths: list[str], n: int, val_share: float, seed: int) -> WindowDataset:
    """The first ``n`` held-out rows of the kept simulations ``paths`` as a dataset: each window
    the model's prediction plus its noise, its truth the simulation's decoded latent."""
    sc = model.scenario
    train, _ = data.split()
    sims = load_simulations(paths, model, train)
    ok = torch.nonzero(sims["converged"])[:, 0]
    held_out = sleep_validation_rows(len(ok), val_share)
    if n > held_out:
        raise ValueError(f"{n} windows asked for, but the training held out only {held_out} simulations")
    ok = ok[:n]
    rows = sims["rows"][ok].numpy()
    y = _noisy_windows(model, sims["mean"][ok], torch.Generator().manual_seed(seed + 1))
    with torch.no_grad():
        hidden = model.decode(sims["z"][ok]).double()
    theta = sc.with_hidden(torch.as_tensor(train.theta[rows], dtype=torch.float64), hidden).numpy()
    return WindowDataset(y.double().numpy(), train.before[rows], theta, sc.mode_of(theta), train.episode[rows], train.start[rows],
                         train.config, train.train_episodes, train.feature_names)


def fresh_truth_windows(model, rated: WindowDataset, rng: np.random.Generator, g: torch.Generator | None) -> WindowDataset:
    """``rated`` with each window's hidden parameters drawn afresh from the scenario's true prior
    and its window the model's prediction at them plus the model's noise (start states and known
    parameters kept; no noise with ``g`` None); windows whose prediction failed are left out."""
    sc = model.scenario
    theta_new, _ = sc.sample_parameters(rng, len(rated))
    theta = sc.with_hidden(torch.as_tensor(rated.theta, dtype=torch.float64), torch.as_tensor(sc.hidden(theta_new))).numpy()
    known = sc.known_parameters(torch.as_tensor(theta))
    with torch.no_grad():
        pred, report = model.predict(torch.as_tensor(np.asarray(sc.hidden(theta)), dtype=torch.float64),
                                     torch.as_tensor(rated.before, dtype=torch.float64), known)
    pred = pred.double()
    y = pred if g is None else pred + model.observation_noise(pred.shape, g).double() * model.feature_std.double()
    ok = (report.converged & torch.isfinite(y).flatten(1).all(-1)).numpy()
    out = dataclasses.replace(rated, windows=y.numpy(), theta=theta, modes=sc.mode_of(theta))
    return out.subset(ok)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--model", required=True)
    ap.add_argument("--windows", type=int, default=300, help="the report's held-out windows")
    ap.add_argument("--rated", type=int, default=150, help="of them, the windows rated (the report's reference windows)")
    ap.add_argument("--seed", type=int, default=0, help="the report's seed (the windows), the noise's and the draws'")
    ap.add_argument("--samples", type=int, default=1000, help="amortized posterior draws per window")
    ap.add_argument("--proposals", type=int, default=64, help="solves per window of the learned prior's exact posterior")
    ap.add_argument("--reference-draws", type=int, default=64, help="solves per window of the true prior's exact posterior")
    ap.add_argument("--noiseless", action="store_true", help="rate the windows as they are, without the model's noise")
    ap.add_argument("--simulations", nargs="*", default=None, help="rate the model's own windows: its kept sleep simulations")
    ap.add_argument("--val-share", type=float, default=0.1, help="with --simulations: the encoder training's --val-share")
    ap.add_argument("--fresh-truth", action="store_true",
                    help="the rated windows' start states with fresh truths from the true prior and windows from the model")
    ap.add_argument("--posteriors", nargs="+", default=list(POSTERIORS), choices=POSTERIORS, help="which posteriors to rate")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    for name in ("windows", "rated", "samples", "proposals", "reference_draws"):
        if getattr(args, name) < 2:
            ap.error(f"--{name.replace('_', '-')} must be >= 2, got {getattr(args, name)}")
    torch.set_num_threads(1)
    data = WindowDataset.load(args.dataset)
    model = load_model(args.model)
    sc = model.scenario
    sc.check_config(data.config, what=f"dataset {args.dataset}")
    if args.simulations and args.fresh_truth:
        ap.error("--simulations and --fresh-truth are two different windows: give one")
    if args.simulations:
        rated = simulated_windows(model, data, args.simulations, args.rated, args.val_share, args.seed)
    else:
        rng, sub = report_windows(data, args.windows, args.seed)
        windows = torch.as_tensor(sub.windows, dtype=torch.float64)
        if not args.noiseless:  # calibration_noisy_windows.py's first noise draw, on all the report's windows
            g = torch.Generator().manual_seed(args.seed + 1)
            windows = windows + model.observation_noise(windows.shape, g) * model.feature_std.double()
        j = reference_windows(rng, len(sub), args.rated)
        rated = dataclasses.replace(sub.subset(j), windows=windows[j].numpy())
        if args.fresh_truth:
            g = None if args.noiseless else torch.Generator().manual_seed(args.seed + 7)
            rated = fresh_truth_windows(model, rated, np.random.default_rng(args.seed + 6), g)
    truth = torch.as_tensor(np.asarray(sc.hidden(rated.theta)), dtype=torch.float64)
    groups = {"all": np.ones(len(rated), dtype=bool),
              **{f"mode {name}": rated.modes == k for k, name in enumerate(sc.mode_names)}, **informativeness(sc, rated)}
    before = torch.as_tensor(rated.before)
    known = sc.known_parameters(torch.as_tensor(rated.theta))
    out = {"dataset": args.dataset, "model": args.model, "simulations": args.simulations, "fresh_truth": args.fresh_truth,
           "windows": len(rated),
           "noisy": not args.noiseless or bool(args.simulations),
           "samples": args.samples, "proposals": args.proposals, "reference_draws": args.reference_draws, "posteriors": {}}

    t0 = time.perf_counter()
    post = Belief(model, args.samples).posterior_samples(torch.as_tensor(rated.windows, dtype=torch.float32),
                                                         generator=torch.Generator().manual_seed(args.seed + 2),
                                                         before=before, theta_known=known).double()
    out["posteriors"]["amortized"] = {"groups": rate_samples(post, truth, groups)}

    t1 = time.perf_counter()
    if "learned_prior_exact" in args.posteriors:
        ref = refine_posterior(model, torch.as_tensor(rated.windows), before, known, RefinementConfig(proposals=args.proposals),
                               generator=torch.Generator().manual_seed(args.seed + 4))
        ess = ref.effective_sample_size.numpy()
        out["posteriors"]["learned_prior_exact"] = {
            "groups": rate_samples(ref.samples, truth, groups, ref.weights), "median_ess": float(np.median(ess)),
            "unconverged_share": float(1 - ref.converged.double().mean()), "seconds": time.perf_counter() - t1}

    t2 = time.perf_counter()
    if args.simulations or "true_prior_exact" not in args.posteriors:  # (not the prior of the model's own windows)
        out["seconds"] = t2 - t0
        emit(out, args.out)
        return
    probs = mode_mass(sc, post, rated.theta)
    cand, w = importance_posterior(model, rated, np.arange(len(rated)), args.reference_draws,
                                   np.random.default_rng(args.seed + 5), mode_probs=probs)
    out["posteriors"]["true_prior_exact"] = {
        "groups": rate_samples(cand, truth, groups, w), "median_ess": float(np.median((1.0 / (w**2).sum(-1)).numpy())),
        "seconds": time.perf_counter() - t2}
    out["seconds"] = time.perf_counter() - t0
    emit(out, args.out)


if __name__ == "__main__":
    main()
