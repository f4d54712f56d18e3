"""Experiment (issue: inference quality): what the 4-player fit could reach with candidates that
cover each episode's posterior: the empirical-Bayes prior's ceiling on episodes.

The fit (``empirical_prior`` on episodes) proposes each episode's candidates without knowing its
truth, and with 40 of them in six dimensions reaches an effective sample size of 2-3: EM's prior
is then where the candidates are, not where the marginal likelihood peaks. This script replaces
the proposal by one that knows each episode's true joint mode (a diagnostic, not a method): per
episode, ``--candidates`` latents from a Gaussian at the latent of that mode's true mean, its
true stds mapped to the latent and times ``--widen``. The importance weights are exact whatever
the proposal, so EM on these candidates (``empirical_prior --from-candidates``, the kept file
below) is the observation model's own best prior on these episodes' windows, up to Monte Carlo
error. A prior there within the targets says the fit's search is what is missing; one off the
truth says the observation model and the windows put it there.

The episodes are the fit's round 0 (``--seed``, ``--shard``, ``--episodes``, ``--min-start``
as ``empirical_prior``'s ``--seed``, ``--shard``, ``--windows``, ``--min-start``: the same
permutation; no wrap-around), each with its ``--episode-windows`` windows; with
``--noisy-windows`` the observation model's noise is added, other draws than the fit's, so do
not pool these candidates with a fit's (``--merge-repeated`` would treat different windows as
one unit). One closed-loop rollout per candidate and window. Writes the candidates as a fit's
round (``--save-candidates DIR``: ``DIR/round0.npz``; EM's start from ``--init-prior``, a fit's
record) and prints the median ESS under the truth's own component; the refit's record has the
ESS under the refitted prior.

The proposal knows the truth's modes, so a ceiling near the truth is partly where the
candidates were put: ``--centre-shift c`` moves every proposal centre by ``c`` of its true
stds in every coordinate (in the latent), a control. Fitted centres that follow the shift say
the candidates, not the windows, placed them.

    python research/prior_ceiling_episodes.py --model runs/eb4_cl/r123.pt --dataset data/intersection4.npz \
        --init-prior runs/eb4_cl/r123.fit.json --episodes 20 --shard 0 2 --seed 24 --candidates 48 \
        --widen 1.5 --noisy-windows --save-candidates runs/eb4_ceiling/s0
"""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.empirical_bayes.empirical_prior import episode_window_rows, fit_windows
from bayes_inverse.inference.empirical_bayes.prior_candidates import save_candidates
from bayes_inverse.inference.empirical_bayes.prior_proposals import latents_inside
from bayes_inverse.inference.empirical_bayes.prior_starts import init_from_record
from bayes_inverse.inference.refinement import log_likelihood
from result_output import emit


def mode_latent_gaussians(model, modes: np.ndarray, widen: float, samples: int = 4096, seed: int = 0):
    """Per joint mode in ``modes``: the latent ``(mean, std)`` ``(h,)`` of the scenario's true
    component (the mean and std of ``samples`` of its own draws, mapped through the latent at the
    mean), the std times ``widen``."""
    sc = model.scenario
    out = {}
    for m in np.unique(modes):
        theta, _ = sc.sample_parameters(np.random.default_rng(seed), samples, modes=np.full(samples, m))
        hid = torch.as_tensor(sc.hidden(theta), dtype=torch.float64)
        mean, std = hid.mean(0), hid.std(0)
        zm = latents_inside(model, mean[None])[0]
        zs = (latents_inside(model, (mean + std)[None])[0] - latents_inside(model, (mean - std)[None])[0]) / 2
        out[int(m)] = (zm, widen * zs.abs().clamp(min=1e-4))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="a fit's model: its decoder, observation model and scenario")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--init-prior", required=True, help="a fit's record (.json): EM's start kept with the candidates")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--shard", type=int, nargs=2, default=(0, 1), metavar=("I", "N"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--candidates", type=int, default=48)
    ap.add_argument("--widen", type=float, default=1.5)
    ap.add_argument("--episode-windows", type=int, default=5)
    ap.add_argument("--min-start", type=int, default=0)
    ap.add_argument("--centre-shift", type=float, default=0.0,
                    help="move every proposal centre by this many of its true stds in every coordinate (a control)")
    ap.add_argument("--noisy-windows", action="store_true")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--save-candidates", required=True)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if min(args.episodes, args.candidates, args.episode_windows) < 1 or not args.widen > 0:
        raise SystemExit("--episodes, --candidates and --episode-windows must be >= 1 and --widen > 0")
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    sc, mc = model.scenario, model.config
    train = fit_windows(WindowDataset.load(args.dataset).split()[0], args.min_start)
    groups = episode_window_rows(train, args.episode_windows)
    g = torch.Generator().manual_seed(args.seed)
    order = torch.randperm(len(groups), generator=g).numpy()  # the fit's permutation of its units
    i, n = args.shard
    units = np.sort(order[i::n][: args.episodes])
    g = torch.Generator().manual_seed(args.seed * 1000 + i)
    P, N, S = groups.shape[1], len(units), args.candidates
    sub = train.subset(groups[units].reshape(-1))
    windows = torch.as_tensor(sub.windows, dtype=torch.float64)
    if args.noisy_windows:
        windows = windows + math.sqrt(mc.likelihood_variance) * model.feature_std.double() * torch.randn(
            windows.shape, generator=g, dtype=torch.float64)
    before = torch.as_tensor(sub.before, dtype=torch.float64)
    known = sc.known_parameters(torch.as_tensor(sub.theta, dtype=torch.float64))
    modes = np.asarray(train.modes[groups[units, 0]])  # the modes the episodes were drawn from
    gauss = mode_latent_gaussians(model, modes, args.widen)
    zm = torch.stack([gauss[int(m)][0] for m in modes])
    zs = torch.stack([gauss[int(m)][1] for m in modes])
    zm = zm + args.centre_shift * zs / args.widen
    z = zm[:, None] + zs[:, None] * torch.randn(N, S, zm.shape[-1], generator=g, dtype=torch.float64)
    log_r = (-0.5 * ((z - zm[:, None]) / zs[:, None]) ** 2 - torch.log(zs[:, None]) - 0.5 * math.log(2 * math.pi)).sum(-1)
    t0 = time.perf_counter()
    with torch.no_grad():
        theta_h = model.decode(z.to(model.box_low.dtype)).double()
    ll = log_likelihood(model, theta_h.repeat_interleave(P, 0), windows, before, known, args.batch).view(N, P, S).sum(1)
    seconds = time.perf_counter() - t0
    start = init_from_record(args.init_prior, mc.prior_components, mc.latent_dim)
    path = Path(args.save_candidates) / "round0.npz"
    save_candidates(path, z, log_r, ll, groups[units], start, mc.prediction)
    # under the truth's own component (a Gaussian in the latent at the mode's centre, unwidened)
    zt, st = zm - args.centre_shift * zs / args.widen, zs / args.widen
    log_pi = (-0.5 * ((z - zt[:, None]) / st[:, None]) ** 2 - torch.log(st[:, None])).sum(-1)
    lw = torch.where(torch.isfinite(ll), ll + log_pi - log_r, torch.full_like(ll, -math.inf))
    ess = 1 / (torch.softmax(lw, -1) ** 2).sum(-1)
    emit({"candidates": str(path), "episodes": N, "candidates_per_episode": S, "windows_per_episode": P,
          "widen": args.widen, "centre_shift": args.centre_shift, "noisy_windows": args.noisy_windows, "seconds_rollouts": seconds,
          "converged_percent": float(100 * torch.isfinite(ll).double().mean()),
          "median_effective_sample_size_under_true_component": float(ess[torch.isfinite(ess)].median())}, args.out)


if __name__ == "__main__":
    main()
