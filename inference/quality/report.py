"""Inference-quality report on held-out windows: the VAE against the MLE baselines.

For a random subset of the validation windows of a dataset:

- VAE: error of the posterior mean and of the MAP (centre of the heaviest k-means cluster)
  against the true hidden parameters, and the negative log-likelihood of the truth under the
  posterior (a Gaussian kernel density over the posterior samples, Scott's bandwidth);
- R-MLE and BP-MLE: error of the estimate after ``mle_calls`` calls of the baseline
  (``mle_calls * 10`` gradient steps) from a uniform or a learned-prior initial guess;
- beyond the paper, on ``is_windows`` of them: a reference posterior by importance sampling
  (``is_samples`` draws from the scenario's true prior, one batched game solve each, weights
  from the same Gaussian observation model as the VAE's; or the true prior's draws within modes
  allocated by the VAE's posterior mode masses and weighed back, ``reference_proposal="modes"``,
  ``reference_posterior.importance_posterior``), and its distance to the VAE's
  posterior (energy distance; error of the VAE's posterior mean against the reference's). The
  energy distance is reported as the plain V-statistic (the issue's figure) and unbiased
  (``posterior_metrics.energy_distance(unbiased=True)``), beside the estimator's floor: the distance between the
  two halves of the reference's own draws, which the plain figure puts above 0.

- calibration: for each window the share of posterior samples whose density (the same kernel
  density) exceeds the truth's, so that the truth lies in the ``a``-highest-density region
  iff that share is below ``a``; the coverage of the truth at ``a`` = 50 % and 90 % and the
  reliability curve (coverage against ``a``; a calibrated posterior lies on the diagonal),
  drawn to ``calibration.png``;
- the learned prior against the scenario's true prior: the weight of each mode (samples
  labelled by ``Scenario.mode_of``) and the mean of the hidden parameters within each mode, and
  for a scenario of several humans the same per human and own mode (``prior_summaries``);
- the decoder's saturation: the share of windows whose posterior mean (its heaviest
  component's) the decoder maps to a pre-``tanh`` output beyond ``SATURATED`` in some entry,
  where ``tanh`` passes less than 3 % of a gradient back (``VAEConfig.preactivation_bound``);
- the posterior's mass on each mode, averaged over the windows of each group, beside the
  share of those windows whose truth is in that mode (over all windows of a dataset an exact
  posterior's average mass is the data's mode share), and on the importance-sampling windows
  the reference posterior's mass beside the VAE's.

- the worst windows: the ``WORST_WINDOWS`` of largest posterior-mean error, with episode,
  start step, NLL of the truth, the posterior's heaviest mode and which coordinates of the
  start state and which features of the window leave the training windows' range
  (``window_support``).

Everything is broken down per mode and by how informative the window is: the window's
position in the episode (early windows show little of a human's intent), and for the highway
whether the human is blocked by the robot (``v_ref < v_des``) or drives freely; and by whether
the window's start state or features leave the training windows' range (where an amortized
encoder extrapolates).

    python -m bayes_inverse.inference.quality.report --model inference/checkpoints/intersection.pt \\
        --dataset data/intersection.npz --out runs/report_intersection
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.envs.observation import ObservationLayout

from ..belief import Belief, kmeans
from ..checkpoints import load_model
from ..mle import MLEstimator
from ..refinement import RefinementConfig, refine_posterior
from .posterior_metrics import (
    CALIBRATION_LEVELS,
    coverage,
    coverage_standard_error,
    energy_distance,
    hdr_rank,
    kde_nll,
    mode_mass,
)
from .prior_summaries import humans_of, per_human_summary, prior_summary
from .reference_posterior import (  # noqa: F401 (re-exported)
    REFERENCE_PROPOSALS,
    cached_reference,
    fill_reference_cache,
    importance_posterior,
    learned_prior_posterior,
    reference_key,
    reference_mode_probs,
    reference_path,
    reference_windows,
    report_windows,
)
from .report_output import markdown, reliability_figure
from .truth_fit import MISFIT_LEVEL, misfit_at_truth, misfit_threshold
from .window_support import features_outside_training_range, outside_training_range


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


SATURATED = 2.5  #: ``|pre-tanh output|`` beyond which the report counts the decoder as saturated (tanh' < 0.027)
WORST_WINDOWS = 10  #: how many of its windows of largest posterior-mean error the report lists
OUTSIDE = "start state or window outside the training range"  #: the group of windows that ``window_support`` flags
MISFIT = "the model misfits the window at the truth"  #: the group of windows that ``truth_fit`` flags


@torch.no_grad()
def decoder_saturation(model, windows: torch.Tensor, before=None, theta_known=None) -> torch.Tensor:
    """Per window, the largest ``|a|`` of the decoder's pre-``tanh`` output at the posterior
    mean (its heaviest component's): ``(B,)`` (``before``, ``theta_known``: as for ``encode_mixture``)."""
    log_w, mu, _ = model.encode_mixture(windows, before, theta_known)
    top = mu[torch.arange(len(mu)), log_w.argmax(-1)]
    return model.decoder(top).abs().amax(-1).double()


def informativeness(scenario, data: WindowDataset) -> dict[str, np.ndarray]:
    """Boolean masks of window groups, named (``Scenario.window_groups``)."""
    return scenario.window_groups(np.asarray(data.start), np.asarray(data.theta))


def _summ(values: torch.Tensor, mask: np.ndarray) -> float | None:
    m = torch.as_tensor(mask)
    return float(values[m].mean()) if m.any() else None


def _median(values: torch.Tensor, mask: np.ndarray) -> float | None:
    """The median over the group (the NLL's mean can be one window's: a truth far in a tail)."""
    m = torch.as_tensor(mask)
    return float(np.median(values[m].double().numpy())) if m.any() else None


def worst_windows(scenario, sub: WindowDataset, mean_err: torch.Tensor, nll: torch.Tensor, mass: np.ndarray,
                  outside: list[list[str]] | None, misfit: torch.Tensor, n: int = WORST_WINDOWS) -> list[dict]:
    """The ``n`` windows of largest posterior-mean error, largest first: episode, start step,
    true mode, error, NLL of the truth, the posterior's heaviest mode and its mass, the
    observation model's misfit at the truth (``misfit``, ``truth_fit.misfit_at_truth``; ``None``
    where the prediction failed), and ``outside``'s entry for it: the names of the start state's
    coordinates and the window's features outside the training range (``window_support``;
    ``None`` without a training split)."""
    rows = []
    for i in torch.argsort(mean_err, descending=True)[:n].tolist():
        k = int(np.argmax(mass[i]))
        rows.append({"episode": int(sub.episode[i]), "start": int(sub.start[i]), "true_mode": scenario.mode_names[int(sub.modes[i])],
                     "posterior_mean_error": float(mean_err[i]), "nll_of_truth": float(nll[i]),
                     "heaviest_mode": scenario.mode_names[k], "heaviest_mode_mass": float(mass[i, k]),
                     "misfit_at_truth": float(misfit[i]) if torch.isfinite(misfit[i]) else None,
                     "outside_training_range": None if outside is None else outside[i]})
    return rows


def build_report(model_path: str, dataset: str, windows: int = 500, samples: int = 1000, mle_calls: int = 5,
                 is_windows: int = 40, is_samples: int = 2000, seed: int = 0, refine: int = 0,
                 reference_cache: str | Path | None = None, reference_proposal: str = "prior",
                 learned_prior_exact: bool = True, training_dataset: str | None = None) -> dict:
    """The report (module docstring) as a dict; ``refine > 0``: also the importance-sampling
    refinement of the posterior (``refinement.refine_posterior``) with that many proposals per
    window, reported as the separate method "refined" beside the amortized posterior.
    ``reference_cache``: a folder where the reference posterior is kept and reused by reports of
    models with the same observation model (``cached_reference``, ``reference_key``; a reference
    by modes only by the same model's).
    ``reference_proposal``: ``"prior"``, the reference's draws are the true prior's; ``"modes"``,
    the true prior's within modes allocated by this model's posterior mode masses (the same
    target, for posteriors far sharper than the prior: ``reference_posterior.importance_posterior``).
    ``learned_prior_exact``: also the model's exact posterior under its learned prior on the
    reference's windows (``is_samples`` more solves per window).
    ``training_dataset``: the dataset whose training split sets the training range (the group
    "outside the training range"), for a ``dataset`` of held-out episodes only (``datasets
    --train-episodes 0``); by default ``dataset``'s own training split, and with neither the group
    is left out."""
    if reference_proposal not in REFERENCE_PROPOSALS:
        raise ValueError(f"reference_proposal must be one of {REFERENCE_PROPOSALS}, got {reference_proposal!r}")
    data = WindowDataset.load(dataset)
    model = load_model(model_path)
    sc = model.scenario
    sc.check_config(data.config, what=f"dataset {dataset}")
    if training_dataset is None:
        train, _ = data.split()
    else:  # checked before anything is solved
        train, _ = WindowDataset.load(training_dataset, sc).split()
        if len(train) == 0:
            raise ValueError(f"training dataset {training_dataset} has no training episodes (train_episodes = 0)")
    rng, sub = report_windows(data, windows, seed)
    idx = np.arange(len(sub))
    g = torch.Generator().manual_seed(seed)
    belief = Belief(model, samples)
    w = torch.as_tensor(sub.windows, dtype=torch.float32)
    truth = torch.as_tensor(sc.hidden(sub.theta))
    before = torch.as_tensor(sub.before)
    known = sc.known_parameters(torch.as_tensor(sub.theta))
    post = belief.posterior_samples(w, generator=g, before=before, theta_known=known).double()
    mean_err = (post.mean(1) - truth).norm(dim=-1)
    cl = kmeans(post, 2, generator=g)
    map_err = (cl.heaviest() - truth).norm(dim=-1)
    nll = kde_nll(post, truth)
    ranks = hdr_rank(post, truth)
    mass = mode_mass(sc, post, sub.theta)
    sat = decoder_saturation(model, w, before, known)
    mle = MLEstimator(sc)
    estimates = {}
    for name, init in (("R-MLE", mle.uniform_guess(len(idx), g)), ("BP-MLE", belief.prior_samples(1, g, batch=len(idx))[:, 0].double())):
        est, sol = init, None
        for _ in range(mle_calls):
            est, _, sol = mle.update(est, w.double(), before, known, warm_start=sol)
        estimates[name] = (est - truth).norm(dim=-1)
    refined = None
    if refine > 0:
        refined = refine_posterior(model, w, before, known, RefinementConfig(proposals=refine), generator=g)
        r_err = (refined.mean() - truth).norm(dim=-1)
        r_nll = kde_nll(refined.samples, truth, refined.weights)
        r_ranks = hdr_rank(refined.samples, truth, weights=refined.weights)
        r_ess = refined.effective_sample_size
        r_mass = mode_mass(sc, refined.samples, sub.theta, refined.weights)
    groups = {"all": np.ones(len(idx), dtype=bool)}
    groups.update({f"mode {m}": sub.modes == k for k, m in enumerate(sc.mode_names) if (sub.modes == k).any()})
    groups.update(informativeness(sc, sub))
    outside = None
    if len(train):  # which coordinates of the start state, then which features of the window, leave the training range
        labels = list(ObservationLayout.of(sc).state_names) + [f"{f} (window)" for f in sub.feature_names]
        flags = np.concatenate([outside_training_range(train.before, sub.before),
                                features_outside_training_range(train.windows, sub.windows)], -1)
        outside = [[labels[c] for c in np.flatnonzero(f)] for f in flags]
        groups[OUTSIDE] = flags.any(-1)
    # whether the observation model explains the window at the truth (one prediction each): where
    # it does not, even the exact posterior is off, whatever the encoder does
    misfit = misfit_at_truth(model, truth, w, before, known)
    misfit_limit = misfit_threshold(int(np.prod(sub.windows.shape[1:])))
    groups[MISFIT] = (misfit > misfit_limit).numpy()
    table = {}
    for gname, mask in groups.items():
        table[gname] = {"windows": int(mask.sum()), "VAE posterior mean": _summ(mean_err, mask), "VAE MAP": _summ(map_err, mask),
                        "VAE NLL of truth": _summ(nll, mask),
                        "VAE median NLL of truth": _median(nll, mask), **{k: _summ(v, mask) for k, v in estimates.items()}}
        if refined is not None:
            table[gname].update({"refined posterior mean": _summ(r_err, mask), "refined NLL of truth": _summ(r_nll, mask),
                                 "refined median NLL of truth": _median(r_nll, mask),
                                 "refined median ESS": float(r_ess[torch.as_tensor(mask)].median()) if mask.any() else None})
    report = {"model": model_path, "dataset": dataset, "training_dataset": training_dataset,
              "scenario": sc.name, "windows": len(idx), "samples": samples,
              "mle_gradient_steps": mle_calls * mle.config.steps, "table": table,
              "calibration": {"levels": [float(a) for a in CALIBRATION_LEVELS],
                              "coverage": {gname: coverage(ranks, mask) for gname, mask in groups.items()},
                              # the windows of an episode share its truth: the figures' error is the episodes' (clustered)
                              "episodes": {gname: len(np.unique(sub.episode[mask])) for gname, mask in groups.items()},
                              "standard_error": {gname: ({f"{a:.2f}": _finite(coverage_standard_error(ranks, mask, sub.episode, a))
                                                          for a in (0.5, 0.9)} if mask.any() else None)
                                                 for gname, mask in groups.items()}},
              "prior": prior_summary(belief, sc, seed=seed),
              **({"prior_per_human": per_human_summary(belief, sc, seed=seed)} if humans_of(sc) > 1 else {}),
              "saturation": {"level": SATURATED, **{gname: {"windows": int(mask.sum()),
                                                             "saturated_percent": float(100 * (sat[mask] > SATURATED).double().mean()),
                                                             "median_max_abs": float(sat[mask].median())}
                                                    for gname, mask in groups.items() if mask.any()}},
              "mode_mass": {gname: {"windows": int(mask.sum()),
                                    "posterior": {m: float(mass[mask, k].mean()) for k, m in enumerate(sc.mode_names)},
                                    "truth": {m: float((sub.modes[mask] == k).mean()) for k, m in enumerate(sc.mode_names)}}
                            for gname, mask in groups.items() if mask.any()}}
    report["worst_windows"] = worst_windows(sc, sub, mean_err, nll, mass, outside, misfit)
    median_misfit = float(misfit.median())
    report["truth_fit"] = {"level": MISFIT_LEVEL, "threshold": misfit_limit, "misfitted_windows": int(groups[MISFIT].sum()),
                           "median_misfit": median_misfit if math.isfinite(median_misfit) else None}
    if refined is not None:
        report["refinement"] = {"proposals": refine, **{k: v for k, v in vars(RefinementConfig(proposals=refine)).items() if k != "proposals"},
                                "converged_percent": float(100 * refined.converged.double().mean()),
                                "coverage": {gname: coverage(r_ranks, mask) for gname, mask in groups.items()},
                                "mode_mass": {gname: {m: float(r_mass[mask, k].mean()) for k, m in enumerate(sc.mode_names)}
                                              for gname, mask in groups.items() if mask.any()}}
    if is_windows > 0:
        j = reference_windows(rng, len(sub), is_windows)
        probs = reference_mode_probs(model, sub, j, seed + 2) if reference_proposal == "modes" else None
        key = None if reference_cache is None else reference_key(model, dataset, seed, windows, is_windows, is_samples, probs)
        ref_s, ref_w = cached_reference(reference_cache, key,
                                        lambda: importance_posterior(model, sub, j, is_samples, rng, mode_probs=probs))
        ref_mean = (ref_w[..., None] * ref_s).sum(1)
        ed = energy_distance(ref_s, ref_w, post[j][:, :500])
        ess = 1.0 / (ref_w**2).sum(-1)
        report["importance_sampling"] = {
            "windows": len(j), "prior_samples": is_samples, "proposal": reference_proposal,
            "median_effective_sample_size": float(ess.median()),
            "energy_distance_mean": float(ed.mean()), "vae_vs_reference_mean_error": float((post[j].mean(1) - ref_mean).norm(dim=-1).mean()),
            "reference_posterior_mean_error": float((ref_mean - truth[j]).norm(dim=-1).mean()),
            "vae_posterior_mean_error": float(mean_err[j].mean()),
        }
        # the estimator's floor: two halves of the reference's draws (independent references of half the size)
        h2 = is_samples // 2
        both = (ref_w[:, :h2].sum(-1) > 0) & (ref_w[:, h2:].sum(-1) > 0)  # windows whose halves both carry weight
        halves = [(ref_s[both][:, sl], ref_w[both][:, sl] / ref_w[both][:, sl].sum(-1, keepdim=True))
                  for sl in (slice(0, h2), slice(h2, None))]
        report["importance_sampling"]["reference_halves_energy_distance"] = float(energy_distance(*halves[0], *halves[1]).mean())
        report["importance_sampling"]["reference_halves_energy_distance_unbiased"] = float(
            energy_distance(*halves[0], *halves[1], unbiased=True).mean())
        ref_cov = coverage(hdr_rank(ref_s, truth[j], weights=ref_w), np.ones(len(j), dtype=bool))
        report["importance_sampling"].update({"reference_coverage_50": ref_cov["0.50"], "reference_coverage_90": ref_cov["0.90"]})
        if refined is not None:
            jj = torch.as_tensor(j)
            report["importance_sampling"].update({
                "refined_energy_distance_mean": float(energy_distance(ref_s, ref_w, refined.samples[jj], refined.weights[jj]).mean()),
                "refined_vs_reference_mean_error": float((refined.mean()[jj] - ref_mean).norm(dim=-1).mean()),
                "refined_posterior_mean_error": float(r_err[jj].mean())})
        ref_mass, vae_mass = mode_mass(sc, ref_s, sub.theta[j], ref_w), mass[j]
        report["importance_sampling"].update({f"reference_mass_{m}": float(ref_mass[:, k].mean()) for k, m in enumerate(sc.mode_names)})
        report["importance_sampling"].update({f"vae_mass_{m}": float(vae_mass[:, k].mean()) for k, m in enumerate(sc.mode_names)})
        # the exact posterior of the model itself, under its learned prior: what a perfect
        # encoder would give; its distance to the reference is the learned prior's share
        vae_j = post[j][:, :500]
        rows = {"reference (true prior)": (ref_s, ref_w)}
        if learned_prior_exact:
            rows["exact under the learned prior"] = learned_prior_posterior(model, sub, j, is_samples, torch.Generator().manual_seed(seed + 1))
        rows["VAE"] = (vae_j, torch.full(vae_j.shape[:2], 1.0 / vae_j.shape[1], dtype=vae_j.dtype))
        if refined is not None:
            rows["refined"] = (refined.samples[jj], refined.weights[jj])
        table_is = {}
        true_mode = np.asarray(sc.mode_of(sub.theta[j]))
        for name, (smp, wt) in rows.items():
            cov = coverage(hdr_rank(smp, truth[j], weights=wt), np.ones(len(j), dtype=bool))
            mm = mode_mass(sc, smp, sub.theta[j], wt)
            ed_j = energy_distance(ref_s, ref_w, smp, wt)
            table_is[name] = {"energy_distance_to_reference": float(ed_j.mean()),
                              # where the distance is: windows by their true mode, and each hidden coordinate's marginal
                              "energy_distance_by_true_mode": {m: _summ(ed_j, true_mode == k) for k, m in enumerate(sc.mode_names)},
                              "energy_distance_per_coordinate": [
                                  float(energy_distance(ref_s[..., c:c + 1], ref_w, smp[..., c:c + 1], wt).mean())
                                  for c in range(smp.shape[-1])],
                              "energy_distance_to_reference_unbiased": float(energy_distance(ref_s, ref_w, smp, wt, unbiased=True).mean()),
                              "energy_distance_to_learned_prior_exact": (
                                  float(energy_distance(*rows["exact under the learned prior"], smp, wt).mean())
                                  if learned_prior_exact else None),
                              "posterior_mean_error": float((((wt[..., None] * smp).sum(1)) - truth[j]).norm(dim=-1).mean()),
                              "coverage_50": cov["0.50"], "coverage_90": cov["0.90"],
                              **{f"mass_{m}": float(mm[:, k].mean()) for k, m in enumerate(sc.mode_names)}}
        report["importance_sampling"]["posteriors"] = table_is
    return report


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Inference-quality report of a trained VAE against the MLE baselines.")
    ap.add_argument("--model", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--windows", type=int, default=500)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--mle-calls", type=int, default=5)
    ap.add_argument("--is-windows", type=int, default=40)
    ap.add_argument("--is-samples", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refine", type=int, default=0, help="proposals per window of the refined posterior (0: not reported)")
    ap.add_argument("--out", default=None, help="folder for report.json and report.md")
    ap.add_argument("--reference-cache", default=None,
                    help="folder keeping the importance-sampling reference, reused by reports of models with the same "
                         "observation model and dataset (prediction horizon, likelihood variance, feature statistics); "
                         "a reference by modes only by the same model's")
    ap.add_argument("--reference-proposal", choices=REFERENCE_PROPOSALS, default="prior",
                    help="the reference's draws: the true prior's, or its draws within modes allocated by the model's "
                         "posterior mode masses (the same target; for sharp posteriors over many modes)")
    ap.add_argument("--no-learned-prior-exact", action="store_true",
                    help="leave out the model's exact posterior under its learned prior (is-samples solves per window)")
    ap.add_argument("--training-dataset", default=None,
                    help="the dataset whose training split sets the training range, for a --dataset of held-out "
                         "episodes only (default: --dataset's own training split)")
    ap.add_argument("--reference-only", action="store_true",
                    help="only compute the reference posterior into --reference-cache (the draws a report with the same "
                         "arguments uses), e.g. beside a training run")
    args = ap.parse_args(argv)
    if args.reference_only:
        if not args.reference_cache:
            ap.error("--reference-only needs --reference-cache")
        path = fill_reference_cache(args.model, args.dataset, args.reference_cache, args.windows, args.is_windows,
                                    args.is_samples, args.seed, args.reference_proposal)
        print(json.dumps({"reference": str(path)}))
        return
    rep = build_report(args.model, args.dataset, args.windows, args.samples, args.mle_calls, args.is_windows, args.is_samples, args.seed,
                       args.refine, args.reference_cache, args.reference_proposal, not args.no_learned_prior_exact,
                       args.training_dataset)
    md = markdown(rep)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(rep, indent=2))
        (out / "report.md").write_text(md)
        reliability_figure(rep, out / "calibration.png")
    print(md)
    print(json.dumps(rep))


if __name__ == "__main__":
    main()
