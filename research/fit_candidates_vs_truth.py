"""Where an empirical-Bayes fit's candidates put each episode, against its truth.

For kept candidate files of a fit on episodes (``empirical_prior --save-candidates``, with
``--episode-windows``), weighed under a fitted prior (``--prior``: a fit's record or model, or
``box``: the box's uniform prior, each candidate by its likelihood alone):

- per unit: the effective sample size, and the error of its weighted posterior mean against the
  truth in each hidden coordinate (files holding the same units, e.g. several rounds, are
  pooled per unit, each file's weights normalized on its own and the files equally weighted);
- per human and own true mode (``prior_summaries``): the mean of those errors (a bias that EM's
  centres inherit) and their median absolute value;
- with ``--likelihood-at-truth E``: for the first ``E`` units whose first human turns left,
  the unit's log-likelihood on its noiseless windows at its truth, at its heaviest candidate,
  and at the truth with the first human's goal of that candidate. A heaviest candidate below
  the truth says the candidates miss the likelihood's peak (the search fails), one above it
  that the observation model prefers it (the model is off). ``E x 3 x episode_windows``
  rollouts.

    python research/fit_candidates_vs_truth.py --dataset data/intersection4.npz \
        --prior runs/eb4_cl/r123.fit.json --model runs/eb4_cl/r123.pt \
        --candidates runs/eb4_cl/r1_s0/round0.npz runs/eb4_cl/r1_s1/round0.npz ... \
        [--units-of <a file>] [--likelihood-at-truth 8] [--out results/.../fit_candidates_vs_truth.json]
"""
from __future__ import annotations

import argparse
import math

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.empirical_bayes.empirical_prior import fit_windows
from bayes_inverse.inference.empirical_bayes.prior_candidates import load_candidates
from bayes_inverse.inference.empirical_bayes.prior_em import candidate_log_weights
from bayes_inverse.inference.empirical_bayes.prior_proposals import box_uniform_log_density
from bayes_inverse.inference.empirical_bayes.prior_starts import init_from_record
from bayes_inverse.inference.quality.prior_summaries import human_dim, own_modes
from bayes_inverse.inference.refinement import log_likelihood
from result_output import emit


def prior_of(path: str, model) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """A fitted mixture ``(log weights, means, stds)`` for ``model``'s latent from a fit's record
    (.json, ``prior_starts.init_from_record``) or a model file; ``None`` for ``"box"``: the box's
    uniform prior (each candidate weighed by its likelihood alone, in the hidden parameters)."""
    if path == "box":
        return None
    if path.endswith(".json"):
        return init_from_record(path, model.config.prior_components, model.config.latent_dim)
    m = load_model(path)
    return tuple(t.double() for t in (m.prior_log_weights, m.prior_means, m.prior_stds))


def pooled_units(paths, fit, prediction: str) -> dict[tuple, tuple[torch.Tensor, torch.Tensor, list[float]]]:
    """Per unit (its rows): candidates ``z (S, h)``, log weights normalized per file then
    equally weighted across files, and each file's effective sample size."""
    units: dict[tuple, list] = {}
    for path in paths:
        c = load_candidates(path)
        if c["prediction"] != prediction:
            raise SystemExit(f"{path}: log-likelihoods of the {c['prediction']} prediction, the model's is {prediction}")
        if fit is None:
            z = c["z"].double()
            lw = torch.where(torch.isfinite(c["log_lik"]), c["log_lik"] - c["log_r"] + box_uniform_log_density(z),
                             torch.full_like(c["log_lik"], -math.inf))
        else:
            lw = candidate_log_weights(c["z"].double(), c["log_r"], c["log_lik"], fit)
        for rows, z, lw_u in zip(c["rows"], c["z"].double(), lw):
            units.setdefault(tuple(int(r) for r in rows), []).append((z, lw_u - torch.logsumexp(lw_u, 0)))
    out = {}
    for key, parts in units.items():
        z = torch.cat([p[0] for p in parts])
        lw = torch.cat([p[1] for p in parts]) - math.log(len(parts))
        ess = [float(1 / (torch.softmax(p[1], 0) ** 2).sum()) for p in parts]
        out[key] = (z, lw, ess)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--model", required=True, help="the fit's model (its decoder, observation model and scenario)")
    ap.add_argument("--prior", required=True, help="the prior the candidates are weighed under (record or model, or box)")
    ap.add_argument("--candidates", nargs="+", required=True)
    ap.add_argument("--min-start", type=int, default=0,
                    help="the fit's --min-start: its candidate files' rows index the training windows starting there or later")
    ap.add_argument("--units-of", default=None, metavar="FILE",
                    help="only the units a candidate file holds (e.g. a pilot's, to compare rounds on its episodes)")
    ap.add_argument("--likelihood-at-truth", type=int, default=0, metavar="E")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    sc = model.scenario
    train = fit_windows(WindowDataset.load(args.dataset).split()[0], args.min_start)
    units = pooled_units(args.candidates, prior_of(args.prior, model), model.config.prediction)
    if args.units_of:
        only = {tuple(int(r) for r in rows) for rows in load_candidates(args.units_of)["rows"]}
        units = {k: v for k, v in units.items() if k in only}
        if len(units) != len(only):
            raise SystemExit(f"--units-of {args.units_of}: {len(only) - len(units)} of its {len(only)} units are in no candidate file")
    keys = sorted(units)
    first_rows = np.array([k[0] for k in keys])
    truth = sc.hidden(train.theta[first_rows])
    with torch.no_grad():
        means = np.stack([(torch.softmax(units[k][1], 0)[:, None] * model.decode(units[k][0].float()).double()).sum(0).numpy()
                          for k in keys])
    err = means - truth
    modes, names, h = sc.mode_of(train.theta[first_rows]), own_modes(sc), human_dim(sc)
    per_mode = []
    for k in range(names.shape[1]):
        for mode in dict.fromkeys(names[:, k]):
            a = names[modes, k] == mode
            sl = slice(k * h, (k + 1) * h)
            per_mode.append({"human": k, "mode": str(mode), "episodes": int(a.sum()),
                             "mean_error": err[a, sl].mean(0).tolist(), "median_abs_error": np.median(np.abs(err[a, sl]), 0).tolist()})
    result = {"candidates": args.candidates, "prior": args.prior, "units": len(keys),
              "median_effective_sample_size_per_file": float(np.median([e for k in keys for e in units[k][2]])),
              "mean_abs_error": float(np.abs(err).mean()), "median_abs_error_per_coordinate": np.median(np.abs(err), 0).tolist(),
              "per_human_mode": per_mode}
    if args.likelihood_at_truth:
        left = [k for k in keys if names[sc.mode_of(train.theta[[k[0]]])[0], 0] == names[0, 0]][: args.likelihood_at_truth]
        if not left:
            raise SystemExit(f"no unit whose first human is in mode {names[0, 0]!r}")
        points = []
        for key in left:
            z, lw, _ = units[key]
            with torch.no_grad():
                best = model.decode(z[lw.argmax()][None].float()).double()[0]
            true = torch.as_tensor(sc.hidden(train.theta[[key[0]]]))[0].double()
            mixed = true.clone()
            mixed[:h] = best[:h]
            points.append(torch.stack([true, best, mixed]))
        rows = np.array(left)
        sub = train.subset(rows.reshape(-1))
        E, P = rows.shape
        ll = log_likelihood(model, torch.stack(points).repeat_interleave(P, 0), torch.as_tensor(sub.windows, dtype=torch.float64),
                            torch.as_tensor(sub.before, dtype=torch.float64),
                            sc.known_parameters(torch.as_tensor(sub.theta, dtype=torch.float64))).view(E, P, 3).sum(1)
        result["likelihood_at_truth"] = {
            "units": E, "columns": ["heaviest candidate", "truth with the first human's goal of the heaviest candidate"],
            "log_likelihood_minus_truth": (ll[:, 1:] - ll[:, :1]).tolist(),
            "first_human_goal_offset": [(p[1, :h] - p[0, :h]).tolist() for p in points]}
    emit(result, args.out)


if __name__ == "__main__":
    main()
