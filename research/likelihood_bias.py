"""Experiment (issue: inference quality): where does the data's best fit lie, against the truth?

An empirical-Bayes prior converges to the prior under which the observation model best explains
the windows. If the model's prediction of a window at the true parameters is not the window's
mean (the data are closed-loop receding-horizon play, the prediction one open-loop game), the
best fit is shifted, and so are the fitted prior's centres and every posterior: the shift is a
floor under the coverage of the truth that no prior fit or encoder removes. Two measurements:

- ``--candidates`` (no solve): kept rounds of ``empirical_prior --save-candidates``. Per episode,
  the best of its candidates (its maximum-likelihood point) and its posterior mean under a prior
  uniform in the hidden parameters (the candidates weighted by likelihood / proposal density);
  per true mode, the mean of their offsets from the truth and its standard error.
- fresh solves: for ``--windows`` windows of each mode, the log-likelihood at the truth plus
  every offset of a ``--grid`` square (the hidden entries of the mode's two varying
  coordinates, or along the only one), per ``--horizons`` prediction horizon. The mean over windows of the
  log-likelihood's gain over the truth's, its best grid offset (the population's best fit: the
  parameter the model's marginal likelihood moves the prior toward) and the fraction of windows
  whose best offset is not the origin; ``--closed-loop`` adds the closed-loop prediction
  (``VAEConfig.prediction``, the receding-horizon play the windows come from). ::

    python research/likelihood_bias.py --model inference/checkpoints/intersection_eb_episodes_noisy.pt \\
        --dataset data/intersection.npz [--candidates runs/cands_s4/round0.npz ...] \\
        [--windows 80 --grid 0.05 11 --horizons 15 30 45 --closed-loop]
"""
from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.empirical_bayes.empirical_prior import load_candidates
from bayes_inverse.inference.refinement import log_likelihood
from bayes_inverse.inference.vae import StructuredVAE
from exact_posterior_by_reweighting import identity_log_jacobian
from result_output import emit


def candidate_offsets(model, data: WindowDataset, files: list[str]) -> dict:
    """Per true mode: the mean offset from the truth of each kept episode's maximum-likelihood
    candidate and of its posterior mean under a uniform prior on the hidden parameters."""
    sc = model.scenario
    cs = [load_candidates(f) for f in files]
    z, log_r, ll = (torch.cat([c[k] for c in cs]) for k in ("z", "log_r", "log_lik"))
    rows = np.concatenate([np.asarray(c["rows"]) for c in cs])
    with torch.no_grad():
        theta = model.decode(z.to(model.box_low.dtype)).double()
    log_jac = identity_log_jacobian(model, z)  # a prior uniform in theta, as a latent density
    ok = torch.isfinite(ll) & torch.isfinite(log_r)
    w = torch.softmax(torch.where(ok, ll - log_r + log_jac, torch.full_like(ll, -math.inf)), -1)
    flat_mean = (w[..., None] * theta).sum(1)
    best = theta[torch.arange(len(theta)), torch.where(ok, ll, torch.full_like(ll, -math.inf)).argmax(-1)]
    truth = torch.as_tensor(np.asarray(sc.hidden(data.theta[rows[:, 0]])), dtype=torch.float64)
    modes = data.modes[rows[:, 0]]
    out = {"files": files, "episodes": len(rows), "predictions": sorted({c["prediction"] for c in cs})}
    for k, name in enumerate(sc.mode_names):
        m = torch.as_tensor(modes == k)
        n = int(m.sum())
        if n < 2:
            continue

        def stats(x):
            d = x[m] - truth[m]
            return {"mean_offset": d.mean(0).tolist(), "standard_error": (d.std(0) / math.sqrt(n)).tolist(),
                    "spread": d.std(0).tolist()}

        out[name] = {"episodes": n, "median_ess": float((1 / (w[m] ** 2).sum(-1)).median()),
                     "best_candidate": stats(best), "uniform_prior_posterior_mean": stats(flat_mean)}
    return out


def grid_offsets(model, data: WindowDataset, coords: list[int], radius: float, points: int) -> dict:
    """The log-likelihood's gain over the truth's on a square of offsets of hidden entries
    ``coords`` around each window's truth (one batched solve per window and offset)."""
    sc = model.scenario
    hidden = torch.as_tensor(np.asarray(sc.hidden(data.theta)), dtype=torch.float64)
    half = points // 2
    axis = radius * torch.arange(-half, half + 1, dtype=torch.float64) / half  # the origin exactly 0
    offsets = torch.stack(torch.meshgrid(*[axis] * len(coords), indexing="ij"), -1).reshape(-1, len(coords))  # the origin included
    cand = hidden[:, None].repeat(1, len(offsets), 1)
    cand[..., coords] = cand[..., coords] + offsets
    theta = torch.as_tensor(data.theta, dtype=torch.float64)
    ll = log_likelihood(model, cand, torch.as_tensor(data.windows), torch.as_tensor(data.before, dtype=torch.float64),
                        sc.known_parameters(theta))
    origin = int((offsets.abs().sum(-1)).argmin())
    ok = torch.isfinite(ll).all(-1)
    gain = ll[ok] - ll[ok, origin : origin + 1]
    mean_gain = gain.mean(0)
    best = int(mean_gain.argmax())
    per_window_best = offsets[gain.argmax(-1)]
    return {"windows": int(ok.sum()), "failed_windows": int((~ok).sum()),
            "best_offset": offsets[best].tolist(), "best_mean_gain_nats": float(mean_gain[best]),
            "per_window_best_offset_median": per_window_best.median(0).values.tolist(),
            "windows_best_not_at_truth_percent": float(100 * (gain.argmax(-1) != origin).double().mean()),
            "mean_gain_by_offset": {",".join(f"{a:+.3f}" for a in o): float(g) for o, g in zip(offsets.tolist(), mean_gain)}}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="a model of the scenario (identity decoder for --candidates)")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--candidates", nargs="*", default=[], help="kept rounds (empirical_prior --save-candidates), pooled")
    ap.add_argument("--windows", type=int, default=0, help="training windows per mode for the grid (0: no grid)")
    ap.add_argument("--grid", type=float, nargs=2, default=[0.03, 7], metavar=("RADIUS", "POINTS"))
    ap.add_argument("--coordinates", type=int, nargs="+", default=None,
                    help="the hidden entries offset on the grid (one or two; default: the first two, or the only one)")
    ap.add_argument("--horizons", type=int, nargs="*", default=[0], help="open-loop prediction horizons (0: the model's)")
    ap.add_argument("--closed-loop", action="store_true", help="also the closed-loop prediction (VAEConfig.prediction)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    points = int(args.grid[1])
    if points < 3 or points % 2 == 0 or args.grid[0] <= 0:
        ap.error(f"--grid needs a radius > 0 and an odd number of points >= 3, got {args.grid}")
    model = load_model(args.model)
    data = WindowDataset.load(args.dataset)
    model.scenario.check_config(data.config, what=f"dataset {args.dataset}")
    h = model.scenario.hidden_dim
    coords = args.coordinates if args.coordinates is not None else list(range(min(2, h)))
    if not 1 <= len(coords) <= 2 or len(set(coords)) != len(coords) or not all(0 <= c < h for c in coords):
        ap.error(f"--coordinates needs one or two distinct hidden entries of 0..{h - 1}, got {coords}")
    out = {"model": args.model, "dataset": args.dataset}
    if args.candidates:
        out["candidates"] = candidate_offsets(model, data, args.candidates)
    if args.windows:
        train, _ = data.split()
        rng = np.random.default_rng(args.seed)
        subs = {}  # the same windows for every horizon
        for k, name in enumerate(model.scenario.mode_names):
            rows = np.flatnonzero(train.modes == k)
            subs[name] = train.subset(np.sort(rng.choice(rows, min(args.windows, len(rows)), replace=False)))
        out["grid"] = {"radius": args.grid[0], "points": points, "coordinates": coords, "by_horizon": {}}
        kinds = [("open_loop", h) for h in args.horizons] + [("closed_loop", 0)] * args.closed_loop
        for kind, h in kinds:
            cfg = dataclasses.replace(model.config, prediction=kind, prediction_horizon=h or model.config.prediction_horizon)
            m = StructuredVAE(model.scenario, cfg, model.feature_mean, model.feature_std)  # the game layer has no weights
            res = {name: grid_offsets(m, sub, coords, args.grid[0], points) for name, sub in subs.items()}
            name = kind if kind == "closed_loop" else str(cfg.prediction_horizon or model.scenario.game.horizon)
            out["grid"]["by_horizon"][name] = res
    emit(out, args.out)


if __name__ == "__main__":
    main()
