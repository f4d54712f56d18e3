"""Inference-quality report on held-out windows: the VAE against the MLE baselines.

For a random subset of the validation windows of a dataset:

- VAE: error of the posterior mean and of the MAP (centre of the heaviest k-means cluster)
  against the true hidden parameters, and the negative log-likelihood of the truth under the
  posterior (a Gaussian kernel density over the posterior samples, Scott's bandwidth);
- R-MLE and BP-MLE: error of the estimate after ``mle_calls`` calls of the baseline
  (``mle_calls * 10`` gradient steps) from a uniform or a learned-prior initial guess;
- beyond the paper, on ``is_windows`` of them: a reference posterior by importance sampling
  (``is_samples`` draws from the scenario's true prior, one batched game solve each, weights
  from the same Gaussian observation model as the VAE's), and its distance to the VAE's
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

Everything is broken down per mode and by how informative the window is: the window's
position in the episode (early windows show little of a human's intent), and for the highway
whether the human is blocked by the robot (``v_ref < v_des``) or drives freely.

    python -m bayes_inverse.inference.report --model inference/checkpoints/intersection.pt \\
        --dataset data/intersection.npz --out runs/report_intersection
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset

from .belief import Belief, kmeans
from .checkpoints import load_model
from .mle import MLEstimator
from .posterior_metrics import CALIBRATION_LEVELS, coverage, energy_distance, hdr_rank, kde_nll, mode_mass
from .prior_summaries import humans_of, per_human_summary, prior_summary
from .refinement import RefinementConfig, log_likelihood, refine_posterior

SATURATED = 2.5  #: |pre-tanh output| beyond which the report counts the decoder as saturated (tanh' < 0.027)


@torch.no_grad()
def decoder_saturation(model, windows: torch.Tensor, before=None, theta_known=None) -> torch.Tensor:
    """Per window, the largest ``|a|`` of the decoder's pre-``tanh`` output at the posterior
    mean (its heaviest component's): ``(B,)`` (``before``, ``theta_known``: as for ``encode_mixture``)."""
    log_w, mu, _ = model.encode_mixture(windows, before, theta_known)
    top = mu[torch.arange(len(mu)), log_w.argmax(-1)]
    return model.decoder(top).abs().amax(-1).double()


def reliability_figure(report: dict, path: Path) -> Path:
    """Coverage of the truth against the nominal level, overall and per window group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cal = report["calibration"]
    fig, ax = plt.subplots(figsize=(4.6, 4.2))
    ax.plot([0, 100], [0, 100], color="#7f7f7f", ls=":", lw=1, label="calibrated")
    for k, (g, cov) in enumerate(cal["coverage"].items()):
        if cov is None:
            continue
        levels = [100 * float(a) for a in cov]
        ax.plot(levels, list(cov.values()), color="black" if g == "all" else f"C{k}", lw=2 if g == "all" else 1,
                marker="o", ms=2.5, label=f"{g} ({report['table'][g]['windows']})")
    refined = (report.get("refinement") or {}).get("coverage", {}).get("all")
    if refined:
        ax.plot([100 * float(a) for a in refined], list(refined.values()), color="black", ls="--", lw=1.5, marker="s", ms=2.5,
                label=f"refined, all ({report['refinement']['proposals']} proposals)")
    ax.set_xlabel("nominal level of the highest-density region [%]")
    ax.set_ylabel("windows whose truth it covers [%]")
    ax.set_title(f"Posterior calibration, {report['scenario']}", fontsize=9)
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def informativeness(scenario, data: WindowDataset) -> dict[str, np.ndarray]:
    """Boolean masks of window groups, named (``Scenario.window_groups``)."""
    return scenario.window_groups(np.asarray(data.start), np.asarray(data.theta))


def _summ(values: torch.Tensor, mask: np.ndarray) -> float | None:
    m = torch.as_tensor(mask)
    return float(values[m].mean()) if m.any() else None


def importance_posterior(model, data: WindowDataset, idx: np.ndarray, n: int, rng: np.random.Generator, batch: int = 4096):
    """Weighted samples ``(B, n, h)``, weights ``(B, n)`` of the reference posterior: ``n`` draws
    of the scenario's true prior per window, weighted by the model's own observation model
    (``refinement.log_likelihood``: its prediction horizon, its likelihood variance), all the
    windows' games solved together in calls of ``batch``."""
    sc = model.scenario
    cand = torch.stack([torch.as_tensor(sc.hidden(sc.sample_parameters(rng, n)[0])) for _ in idx])
    known = sc.known_parameters(torch.as_tensor(data.theta[idx]))
    logw = log_likelihood(model, cand, torch.as_tensor(data.windows[idx]), torch.as_tensor(data.before[idx]), known, batch)
    return cand, torch.softmax(logw, -1)


def reference_key(model, dataset: str, seed: int, windows: int, is_windows: int, is_samples: int) -> dict:
    """What the reference posterior of ``build_report`` depends on: the dataset's bytes, the
    windows drawn (seed and counts) and the model's observation model (prediction horizon,
    likelihood variance, feature normalization). Two models that agree on these have the same
    reference, whatever their priors and encoders."""
    c = model.config
    return {"format": 1, "scenario": model.scenario.name, "dataset_sha256": hashlib.sha256(Path(dataset).read_bytes()).hexdigest(),
            "seed": seed, "windows": windows, "is_windows": is_windows, "is_samples": is_samples,
            "prediction_horizon": c.prediction_horizon if c.prediction == "open_loop" else 0, "likelihood_variance": c.likelihood_variance,
            "feature_mean": model.feature_mean.tolist(), "feature_std": model.feature_std.tolist(),
            # the open-loop prediction's keys are those of the references cached before it had a name
            **({"prediction": c.prediction} if c.prediction != "open_loop" else {}),
            **({"outlier_share": c.outlier_share, "outlier_variance": c.outlier_variance} if c.outlier_share else {})}


def reference_path(cache: str | Path, key: dict) -> Path:
    """The file of the reference with ``key`` in the folder ``cache``."""
    return Path(cache) / f"reference_{hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]}.npz"


def cached_reference(cache: str | Path | None, key: dict | None, compute) -> tuple[torch.Tensor, torch.Tensor]:
    """``compute()``'s reference samples and weights, kept in ``cache`` (a folder; ``None``: no
    cache) as ``reference_<hash of key>.npz``: read back (numbers only, no pickles) when that file
    exists, after checking its stored key is ``key``; written otherwise. Without a cache no key
    is needed (``reference_key`` reads the whole dataset to hash it)."""
    if cache is None:
        return compute()
    text = json.dumps(key, sort_keys=True)
    path = reference_path(cache, key)
    if path.exists():
        with np.load(path, allow_pickle=False) as f:
            if set(f.files) != {"key", "samples", "weights"} or json.loads(str(f["key"])) != key:
                raise ValueError(f"{path}: not the reference of this report (a different key or fields {sorted(f.files)}); "
                                 f"remove it or use another --reference-cache")
            return torch.as_tensor(f["samples"]), torch.as_tensor(f["weights"])
    samples, weights = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, key=np.array(text), samples=samples.numpy(), weights=weights.numpy())
    tmp.replace(path)
    return samples, weights


def learned_prior_posterior(model, data: WindowDataset, idx: np.ndarray, n: int, generator: torch.Generator,
                            batch: int = 4096):
    """Weighted samples ``(B, n, h)`` and weights ``(B, n)`` of the model's exact posterior under
    its own learned prior: ``n`` decoded ``z ~ N(0, I)`` per window, weighted by the model's
    observation model (``refinement.log_likelihood``)."""
    sc = model.scenario
    with torch.no_grad():
        cand = model.decode(model.draw_prior_latents(generator, len(idx), n)).double()
    known = sc.known_parameters(torch.as_tensor(data.theta[idx]))
    logw = log_likelihood(model, cand, torch.as_tensor(data.windows[idx]), torch.as_tensor(data.before[idx]), known, batch)
    return cand, torch.softmax(logw, -1)


def report_windows(data: WindowDataset, windows: int, seed: int) -> tuple[np.random.Generator, WindowDataset]:
    """The report's random stream and its ``windows`` held-out windows of ``data`` (its
    validation split; all of it when the split is empty), drawn first from that stream."""
    _, val = data.split()
    if len(val) == 0:
        val = data
    rng = np.random.default_rng(seed)
    return rng, val.subset(np.sort(rng.choice(len(val), min(windows, len(val)), replace=False)))


def reference_windows(rng: np.random.Generator, n: int, is_windows: int) -> np.ndarray:
    """Which of the report's ``n`` windows get the importance-sampling reference (the stream's next draw)."""
    return np.sort(rng.choice(n, min(is_windows, n), replace=False))


def fill_reference_cache(model_path: str, dataset: str, reference_cache: str | Path, windows: int = 500,
                         is_windows: int = 40, is_samples: int = 2000, seed: int = 0) -> Path:
    """Compute (or check) the reference posterior that ``build_report`` with the same arguments
    would use, and keep it in ``reference_cache`` (``cached_reference``), without the rest of the
    report: the same draws, so a later report reads it instead of solving. Returns its file."""
    data = WindowDataset.load(dataset)
    model = load_model(model_path)
    model.scenario.check_config(data.config, what=f"dataset {dataset}")
    if is_windows < 1:
        raise ValueError(f"is_windows must be >= 1 for a reference, got {is_windows}")
    rng, sub = report_windows(data, windows, seed)
    j = reference_windows(rng, len(sub), is_windows)
    key = reference_key(model, dataset, seed, windows, is_windows, is_samples)
    cached_reference(reference_cache, key, lambda: importance_posterior(model, sub, j, is_samples, rng))
    return reference_path(reference_cache, key)


def build_report(model_path: str, dataset: str, windows: int = 500, samples: int = 1000, mle_calls: int = 5,
                 is_windows: int = 40, is_samples: int = 2000, seed: int = 0, refine: int = 0,
                 reference_cache: str | Path | None = None) -> dict:
    """The report (module docstring) as a dict; ``refine > 0``: also the importance-sampling
    refinement of the posterior (``refinement.refine_posterior``) with that many proposals per
    window, reported as the separate method "refined" beside the amortized posterior.
    ``reference_cache``: a folder where the reference posterior is kept and reused by reports of
    models with the same observation model (``cached_reference``, ``reference_key``)."""
    data = WindowDataset.load(dataset)
    model = load_model(model_path)
    sc = model.scenario
    sc.check_config(data.config, what=f"dataset {dataset}")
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
    table = {}
    for gname, mask in groups.items():
        table[gname] = {"windows": int(mask.sum()), "VAE posterior mean": _summ(mean_err, mask), "VAE MAP": _summ(map_err, mask),
                        "VAE NLL of truth": _summ(nll, mask), **{k: _summ(v, mask) for k, v in estimates.items()}}
        if refined is not None:
            table[gname].update({"refined posterior mean": _summ(r_err, mask), "refined NLL of truth": _summ(r_nll, mask),
                                 "refined median ESS": float(r_ess[torch.as_tensor(mask)].median()) if mask.any() else None})
    report = {"model": model_path, "dataset": dataset, "scenario": sc.name, "windows": len(idx), "samples": samples,
              "mle_gradient_steps": mle_calls * mle.config.steps, "table": table,
              "calibration": {"levels": [float(a) for a in CALIBRATION_LEVELS],
                              "coverage": {gname: coverage(ranks, mask) for gname, mask in groups.items()}},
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
    if refined is not None:
        report["refinement"] = {"proposals": refine, **{k: v for k, v in vars(RefinementConfig(proposals=refine)).items() if k != "proposals"},
                                "converged_percent": float(100 * refined.converged.double().mean()),
                                "coverage": {gname: coverage(r_ranks, mask) for gname, mask in groups.items()},
                                "mode_mass": {gname: {m: float(r_mass[mask, k].mean()) for k, m in enumerate(sc.mode_names)}
                                              for gname, mask in groups.items() if mask.any()}}
    if is_windows > 0:
        j = reference_windows(rng, len(sub), is_windows)
        key = None if reference_cache is None else reference_key(model, dataset, seed, windows, is_windows, is_samples)
        ref_s, ref_w = cached_reference(reference_cache, key, lambda: importance_posterior(model, sub, j, is_samples, rng))
        ref_mean = (ref_w[..., None] * ref_s).sum(1)
        ed = energy_distance(ref_s, ref_w, post[j][:, :500])
        ess = 1.0 / (ref_w**2).sum(-1)
        report["importance_sampling"] = {
            "windows": len(j), "prior_samples": is_samples, "median_effective_sample_size": float(ess.median()),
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
        lp_s, lp_w = learned_prior_posterior(model, sub, j, is_samples, torch.Generator().manual_seed(seed + 1))
        vae_j = post[j][:, :500]
        rows = {"reference (true prior)": (ref_s, ref_w), "exact under the learned prior": (lp_s, lp_w),
                "VAE": (vae_j, torch.full(vae_j.shape[:2], 1.0 / vae_j.shape[1], dtype=vae_j.dtype))}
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
                              "energy_distance_to_learned_prior_exact": float(energy_distance(lp_s, lp_w, smp, wt).mean()),
                              "posterior_mean_error": float((((wt[..., None] * smp).sum(1)) - truth[j]).norm(dim=-1).mean()),
                              "coverage_50": cov["0.50"], "coverage_90": cov["0.90"],
                              **{f"mass_{m}": float(mm[:, k].mean()) for k, m in enumerate(sc.mode_names)}}
        report["importance_sampling"]["posteriors"] = table_is
    return report


def markdown(report: dict) -> str:
    cols = ["windows", "VAE posterior mean", "VAE MAP", "VAE NLL of truth", "R-MLE", "BP-MLE"]
    if "refinement" in report:
        cols += ["refined posterior mean", "refined NLL of truth", "refined median ESS"]
    lines = [f"Inference quality, {report['scenario']}: {report['windows']} held-out windows, {report['samples']} posterior "
             f"samples, MLE after {report['mle_gradient_steps']} gradient steps. Errors: Euclidean norm of the hidden-parameter "
             "error.", "", "| group | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    for g, row in report["table"].items():
        vals = [("-" if row[c] is None else (f"{row[c]:.4f}" if isinstance(row[c], float) else str(row[c]))) for c in cols]
        lines.append(f"| {g} | " + " | ".join(vals) + " |")
    cal = report.get("calibration")
    if cal:
        lines += ["", "Calibration: coverage of the truth by the posterior's 50 % and 90 % highest-density regions "
                  "(percent of windows; nominal 50 / 90).", "", "| group | windows | 50 % HDR | 90 % HDR |", "|---|---:|---:|---:|"]
        for g, cov in cal["coverage"].items():
            if cov is not None:
                lines.append(f"| {g} | {report['table'][g]['windows']} | {cov['0.50']:.1f} | {cov['0.90']:.1f} |")
    if report.get("refinement"):
        rf = report["refinement"]
        lines += ["", f"Refined posterior (importance sampling through the solver, `refinement.py`): {rf['proposals']} proposals "
                  f"per window from q widened {rf['widen']:g}x with {rf['prior_share']:g} of them from the prior; "
                  f"{rf['converged_percent']:.1f} % of the proposals' solves converged. Coverage of the truth by its "
                  "50 % and 90 % highest-density regions, and its mass per mode:", "",
                  "| group | 50 % HDR | 90 % HDR | mass per mode |", "|---|---:|---:|---|"]
        for g, cov in rf["coverage"].items():
            if cov is not None:
                mass = " / ".join(f"{v:.3f}" for v in rf["mode_mass"][g].values())
                lines.append(f"| {g} | {cov['0.50']:.1f} | {cov['0.90']:.1f} | {mass} |")
    fmt = lambda v: "-" if v is None else "(" + ", ".join(f"{x:.3f}" for x in v) + ")"  # noqa: E731
    if report.get("prior"):
        lines += ["", "Learned prior against the true prior (samples labelled by the scenario's `mode_of`): weight, and "
                  "mean of the hidden parameters per mode.", "", "| mode | weight | true weight | mean | true mean |",
                  "|---|---:|---:|---|---|"]
        for m, r in report["prior"].items():
            lines.append(f"| {m} | {r['weight']:.3f} | {r['true_weight']:.3f} | {fmt(r['mean'])} | {fmt(r['true_mean'])} |")
    if report.get("prior_per_human"):
        lines += ["", "Each human's prior (its own modes, its own hidden parameters; the same samples): weight, mean, "
                  "largest error of the mean.", "", "| human | mode | weight | true weight | mean | true mean | largest error |",
                  "|---|---|---:|---:|---|---|---:|"]
        for row in report["prior_per_human"]:
            for m, r in row.items():
                if m != "human":
                    err = "-" if r["max_abs_mean_error"] is None else f"{r['max_abs_mean_error']:.3f}"
                    lines.append(f"| {row['human']} | {m} | {r['weight']:.3f} | {r['true_weight']:.3f} | {fmt(r['mean'])} | "
                                 f"{fmt(r['true_mean'])} | {err} |")
    if report.get("saturation"):
        sat = dict(report["saturation"])
        level = sat.pop("level")
        lines += ["", f"Decoder saturation at the posterior means: windows whose largest pre-tanh output |a| exceeds "
                  f"{level:g} (tanh' < {1 - math.tanh(level) ** 2:.3f}), and the median largest |a|.", "",
                  "| group | windows | saturated % | median max abs(a) |", "|---|---:|---:|---:|"]
        for g, r in sat.items():
            lines.append(f"| {g} | {r['windows']} | {r['saturated_percent']:.1f} | {r['median_max_abs']:.2f} |")
    if report.get("mode_mass"):
        names = list(next(iter(report["mode_mass"].values()))["posterior"])
        lines += ["", "Posterior mass per mode, averaged over each group's windows, beside the share of those windows "
                  "whose truth is in the mode (over a whole dataset, an exact posterior's average is that share).", "",
                  f"| group | windows | posterior mass {' / '.join(names)} | truth {' / '.join(names)} |", "|---|---:|---:|---:|"]
        for g, r in report["mode_mass"].items():
            post = " / ".join(f"{r['posterior'][m]:.3f}" for m in names)
            true = " / ".join(f"{r['truth'][m]:.3f}" for m in names)
            lines.append(f"| {g} | {r['windows']} | {post} | {true} |")
    if "importance_sampling" in report:
        isr = dict(report["importance_sampling"])
        table_is = isr.pop("posteriors", None)
        lines += ["", "Reference posterior by importance sampling: " + ", ".join(f"{k} {v:.4g}" for k, v in isr.items())]
        if table_is:
            names = [k[5:] for k in next(iter(table_is.values())) if k.startswith("mass_")]
            lines += ["", f"On these {isr['windows']} windows: each posterior's energy distance to the reference (true prior) and "
                      "to the model's exact posterior under its learned prior (the best an encoder can do), the error of "
                      "its mean, its coverage of the truth, and its mass per mode.", "",
                      f"| posterior | ED to reference | the same, unbiased | ED to exact under learned prior | mean error | 50 % HDR | "
                      f"90 % HDR | mass {' / '.join(names)} |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
            for name, r in table_is.items():
                mass = " / ".join(f"{r['mass_' + m]:.3f}" for m in names)
                lines.append(f"| {name} | {r['energy_distance_to_reference']:.4f} | {r['energy_distance_to_reference_unbiased']:.4f} | "
                             f"{r['energy_distance_to_learned_prior_exact']:.4f} | "
                             f"{r['posterior_mean_error']:.4f} | {r['coverage_50']:.1f} | {r['coverage_90']:.1f} | {mass} |")
            first = next(iter(table_is.values()))
            if "energy_distance_by_true_mode" in first:
                modes = list(first["energy_distance_by_true_mode"])
                lines += ["", "Where the distance to the reference is: its mean over the windows of each true mode, and the "
                          "energy distance of each hidden coordinate's marginal.", "",
                          f"| posterior | ED, windows of true mode {' / '.join(modes)} | ED of coordinate "
                          f"{' / '.join(str(c) for c in range(len(first['energy_distance_per_coordinate'])))} |", "|---|---:|---:|"]
                fmt = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
                for name, r in table_is.items():
                    lines.append(f"| {name} | {' / '.join(fmt(v) for v in r['energy_distance_by_true_mode'].values())} | "
                                 f"{' / '.join(f'{v:.4f}' for v in r['energy_distance_per_coordinate'])} |")
    return "\n".join(lines) + "\n"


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
                         "observation model and dataset (prediction horizon, likelihood variance, feature statistics)")
    ap.add_argument("--reference-only", action="store_true",
                    help="only compute the reference posterior into --reference-cache (the draws a report with the same "
                         "arguments uses), e.g. beside a training run")
    args = ap.parse_args(argv)
    if args.reference_only:
        if not args.reference_cache:
            ap.error("--reference-only needs --reference-cache")
        path = fill_reference_cache(args.model, args.dataset, args.reference_cache, args.windows, args.is_windows,
                                    args.is_samples, args.seed)
        print(json.dumps({"reference": str(path)}))
        return
    rep = build_report(args.model, args.dataset, args.windows, args.samples, args.mle_calls, args.is_windows, args.is_samples, args.seed,
                       args.refine, args.reference_cache)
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
