"""An empirical-Bayes prior: a mixture fitted to the training windows' marginal likelihood by Monte Carlo EM.

The paper's VAE learns its prior through the ELBO, a bound that is loose where a Gaussian
``q`` cannot follow the model's posterior, and whose optimum trades marginal likelihood for
posteriors easy to fit (``BENCHMARKS.md``: the intersection's learned prior explains held-out
windows 0.16 nats per window worse than the true prior; the observation model's best two-mode
prior is close to the truth). This module fits the prior of a VAE with ``decoder = "identity"``
and ``latent_prior = "mixture"`` (``theta_h = squash(z)``, ``z ~ sum_k w_k N(m_k, diag s_k^2)``)
to the windows' marginal likelihood itself, with no encoder in the loop:

1. Round ``r`` takes ``windows`` training windows (fresh ones each round) and ``candidates``
   latents per window from a proposal ``r_r``: round 0 the box's uniform distribution (``z =
   atanh(u)``, ``u`` uniform on ``(-1, 1)^h``), later rounds the previous round's fit with its
   standard deviations times ``widen``, mixed with a ``defensive`` share of the uniform one. The
   log-likelihood of every candidate is one game solve (``refinement.log_likelihood``: the
   model's observation model), all of a round's solves batched.
2. With the candidates fixed, EM on the importance-sampling estimate of the marginal likelihood
   ``log p_pi(y_n) ~ log mean_j pi(z_nj) p(y_n | z_nj) / r(z_nj)`` (``em_fit``): the
   responsibilities of the pairs (candidate, component) per window, then each component's
   weight, mean and variance; from the previous round's fit (round 0: k-means of the windows'
   posterior means under the uniform prior). No gradient goes through the solver.

With ``episode_windows = P`` the unit of the fit is an episode instead of a window: the
windows of one episode are one human's, with one parameter vector, so an episode's candidates
are weighed by the product of ``P`` of its windows' likelihoods (evenly spread over the episode,
its last window, where the human reaches its goal, included). Windows taken one by one lose
that: each window gets parameters of its own, and what only late windows say (where a goal
lies) is spread thin over the prior instead of pinned per human.

The parts live beside this module: EM (``prior_em``), its starts (``prior_starts``), the
candidates' proposals (``prior_proposals``), kept candidates and refits without solving
(``prior_candidates``) and summaries of a fitted prior (``prior_summaries``).

The encoder is then trained on the ELBO with that prior fixed (``train --init <this file>
--decoder identity --latent-prior mixture --freeze-decoder``).

    python -m bayes_inverse.inference.empirical_prior --dataset data/intersection.npz \\
        --out runs/intersection_eb/prior.pt [--windows 300] [--candidates 300] [--rounds 3]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import WindowDataset

from .checkpoints import load_model, save_model
from .prior_candidates import load_candidates, refit_from_candidates, save_candidates  # noqa: F401 (re-exported)
from .prior_em import candidate_log_weights, em_fit, log_gauss, median_effective_sample_size  # noqa: F401 (re-exported)
from .prior_newton import DIFFERENCES, episode_residuals, model_newton_adapter
from .prior_proposals import (  # noqa: F401 (re-exported)
    ADAPT_BLOCKS,
    EPISODE_PROPOSALS,
    U_EDGE,
    adapted_moments,
    box_uniform_log_density,
    draw_candidates,
    encoder_proposal,
    episode_moments,
    latents_inside,
    mixture_log_density_of_stages,
    player_blocks,
    previous_stds,
    stage_sizes,
    staged_candidates,
)
from .prior_starts import init_from_record, kmeans_start, mixture_init_from, mixture_of_samples  # noqa: F401 (re-exported)
from .refinement import log_likelihood
from .vae import PREDICTIONS, StructuredVAE, default_config

Tensor = torch.Tensor
#: how a fit's later stages adapt (``EmpiricalPriorConfig.adapt_method``)
ADAPT_METHODS = ("moments", "gauss_newton")


@dataclass(frozen=True)
class EmpiricalPriorConfig:
    """Sizes of the fit (module docstring)."""

    windows: int = 300  #: training windows per round (with ``episode_windows``: training episodes)
    candidates: int = 300  #: candidates per window and round (one solve each)
    rounds: int = 3
    widen: float = 2.0  #: later rounds' proposal: the fit's stds times this
    defensive: float = 0.1  #: later rounds' share of the box's uniform proposal
    iterations: int = 50  #: EM iterations per round
    proposal_share: float = 0.7  #: with a proposal model: the share of candidates from its per-window proposal
    proposal_widen: float = 1.5  #: with a proposal model: its posterior's stds times this; an adapted stage's too
    proposal_samples: int = 64  #: with a proposal model: its posterior draws per window (for the moments)
    #: with a proposal model and ``episode_windows``: an episode's Gaussian from its windows'
    #: (``prior_proposals.episode_moments``): ``"narrowest"``, its most concentrated window's, or
    #: ``"product"``, the precision-weighted product of all its windows' Gaussians
    episode_proposal: str = "narrowest"
    #: fit on the windows starting at this step or later only. Every episode has the same window
    #: starts, so the choice does not depend on the parameters: the chosen windows' marginal
    #: likelihood is maximized by the same prior (the true one, if the observation model, its noise
    #: included, is right about the windows: see ``noisy_windows``). Late windows
    #: say most about goals the human stops at (the intersection's straight goal)
    min_start: int = 0
    #: fit to the windows with the observation model's own noise added (fresh draws each round,
    #: Gaussian of variance ``likelihood_variance`` in z-scored feature units). The real windows
    #: are nearly noiseless (``benchmarks/residual_at_truth.py``); against a noisy observation
    #: model the marginal likelihood of noiseless windows is maximized by a prior that puts its
    #: mass where the windows are least sensitive to the parameters, not by the true prior. With
    #: the noise added, the windows are what the model says they are and the true prior is again
    #: the maximizer (for a right prediction). The noise added is the Gaussian's only, also for a
    #: robust model (``VAEConfig.outlier_share``), whose broad component stands for windows the
    #: data already hold (another equilibrium than the prediction's)
    noisy_windows: bool = False
    #: pool this many windows of each training episode (evenly spread over its window starts,
    #: the first and the last included): the windows of an episode are one human's, with one
    #: parameter vector, so each of its candidates is weighed by the product of those windows'
    #: likelihoods, and ``windows`` counts episodes per round (``windows x candidates x
    #: episode_windows`` solves). The marginal likelihood is then the episodes': what the prior
    #: of the humans is fitted to. 0: every window on its own, with its own parameters
    episode_windows: int = 0
    std_floor: float = 1e-3
    batch: int = 4096  #: games per solver call
    #: ``(i, n)``: fit the ``i``-th of ``n`` disjoint parts of the units (the units in the seed's
    #: order, every ``n``-th from the ``i``-th), so that ``n`` processes with the same seed share a
    #: dataset's units out without overlap (their candidate files pooled by
    #: ``refit_from_candidates``); each part draws its candidates from a stream of its own
    shard: tuple[int, int] = (0, 1)
    #: draw each round's candidates in this many stages, each unit's later stages from a
    #: Gaussian adapted to its candidates so far (``prior_proposals``; 1: one stage)
    adapt_stages: int = 1
    adapt_shrink: float = 0.5  #: an adapted Gaussian's stds are at least this times the unit's previous ones
    #: the density staged candidates are weighed by: ``"mixture"``, the stages' (lower variance,
    #: consistent), or ``"own"``, each candidate's own stage's (unbiased; ``prior_proposals``)
    stage_density: str = "mixture"
    #: how the stages adapt: ``"joint"``, every coordinate to the whole likelihood's weights, or
    #: ``"players"``, each player's hidden parameters to the weights of its own features' part of
    #: the likelihood (``prior_proposals.adapted_moments``, ``player_blocks``)
    adapt_blocks: str = "joint"
    #: how a later stage's Gaussians are made: ``"moments"``, the weighted moments of the unit's
    #: candidates so far (``prior_proposals.adapted_moments``), or ``"gauss_newton"``, a
    #: Gauss-Newton step from its best candidate by finite differences through the prediction,
    #: with the Laplace approximation's stds (``prior_newton``; ``2 h + 1`` more predictions per
    #: window and stage)
    adapt_method: str = "moments"
    #: with ``adapt_method = "gauss_newton"``: steps per adaptation, each kept only where it
    #: improves the unit's best point (``prior_newton.newton_adapter``)
    newton_iterations: int = 1
    #: with ``adapt_method = "gauss_newton"``: the Jacobian's finite differences, ``"central"``
    #: (``2 h + 1`` predictions per window and step) or ``"forward"`` (``h + 1``)
    newton_differences: str = "central"
    #: score this many pilot candidates per unit (in ``pilot_stages`` adapted stages) by the
    #: ``pilot_prediction`` of the same observation model, and start each unit's stages from the
    #: Gaussian adapted to them (``prior_proposals``; 0: no pilot)
    pilot_candidates: int = 0
    pilot_stages: int = 1
    pilot_prediction: str = "open_loop"

    def __post_init__(self):
        if min(self.windows, self.candidates, self.rounds, self.iterations, self.batch) < 1:
            raise ValueError(f"windows, candidates, rounds, iterations and batch must be >= 1, got {self}")
        if not (self.widen > 0 and 0 < self.defensive < 1 and self.std_floor > 0):
            raise ValueError(f"widen and std_floor must be > 0 and defensive in (0, 1), got {self}")
        if not (0 < self.proposal_share < 1 and self.proposal_widen > 0 and self.proposal_samples >= 2):
            raise ValueError(f"proposal_share must be in (0, 1), proposal_widen > 0 and proposal_samples >= 2, got {self}")
        if self.min_start < 0:
            raise ValueError(f"min_start must be >= 0, got {self.min_start}")
        if self.episode_windows < 0:
            raise ValueError(f"episode_windows must be >= 0, got {self.episode_windows}")
        if not (isinstance(self.adapt_stages, int) and 1 <= self.adapt_stages <= self.candidates and 0 < self.adapt_shrink <= 1):
            raise ValueError(f"adapt_stages must be an integer in [1, candidates] and adapt_shrink in (0, 1], got "
                             f"{self.adapt_stages!r}, {self.adapt_shrink!r}")
        if not (isinstance(self.pilot_candidates, int) and self.pilot_candidates >= 0 and isinstance(self.pilot_stages, int)
                and 1 <= self.pilot_stages <= max(1, self.pilot_candidates) and self.pilot_prediction in PREDICTIONS):
            raise ValueError(f"pilot_candidates must be an integer >= 0, pilot_stages in [1, pilot_candidates] and "
                             f"pilot_prediction one of {PREDICTIONS}, got {self.pilot_candidates!r}, {self.pilot_stages!r}, "
                             f"{self.pilot_prediction!r}")
        if self.episode_proposal not in EPISODE_PROPOSALS:
            raise ValueError(f"episode_proposal must be one of {EPISODE_PROPOSALS}, got {self.episode_proposal!r}")
        if self.adapt_blocks not in ADAPT_BLOCKS:
            raise ValueError(f"adapt_blocks must be one of {ADAPT_BLOCKS}, got {self.adapt_blocks!r}")
        if self.adapt_method not in ADAPT_METHODS:
            raise ValueError(f"adapt_method must be one of {ADAPT_METHODS}, got {self.adapt_method!r}")
        if not (isinstance(self.newton_iterations, int) and self.newton_iterations >= 1):
            raise ValueError(f"newton_iterations must be an integer >= 1, got {self.newton_iterations!r}")
        if self.newton_differences not in DIFFERENCES:
            raise ValueError(f"newton_differences must be one of {DIFFERENCES}, got {self.newton_differences!r}")
        if self.adapt_method == "gauss_newton" and self.adapt_blocks != "joint":
            raise ValueError("adapt_method 'gauss_newton' adapts every coordinate at once; it takes adapt_blocks 'joint'")
        if self.stage_density not in ("mixture", "own"):
            raise ValueError(f"stage_density must be 'mixture' or 'own', got {self.stage_density!r}")
        i, n = self.shard
        if not (isinstance(i, int) and isinstance(n, int) and 0 <= i < n):
            raise ValueError(f"shard must be (i, n) with 0 <= i < n, got {self.shard}")


def episode_window_rows(data: WindowDataset, per_episode: int) -> np.ndarray:
    """Rows ``(E, per_episode)`` of ``data``: for each of its episodes (in the order of their
    index) ``per_episode`` of its windows evenly spread over their starts, the first and the last
    included (``EmpiricalPriorConfig.episode_windows``)."""
    episodes = np.unique(data.episode)
    out = np.empty((len(episodes), per_episode), dtype=np.int64)
    for i, e in enumerate(episodes):
        rows = np.flatnonzero(data.episode == e)
        if len(rows) < per_episode:
            raise ValueError(f"episode {int(e)} has {len(rows)} windows, fewer than episode_windows = {per_episode}")
        rows = rows[np.argsort(data.start[rows], kind="stable")]
        out[i] = rows[np.round(np.linspace(0, len(rows) - 1, per_episode)).astype(np.int64)]
    return out


def fit_empirical_prior(model: StructuredVAE, data: WindowDataset, config: EmpiricalPriorConfig | None = None,
                        generator: torch.Generator | None = None, init: tuple[Tensor, Tensor, Tensor] | None = None,
                        proposal: StructuredVAE | None = None, candidates_out: str | Path | None = None) -> dict:
    """Fit ``model``'s mixture prior to the windows of ``data`` (module docstring) and set it
    (``set_latent_prior``); returns the record of the fit: per round the windows, the solves'
    convergence, the median effective sample size of the candidates and the EM trace, and the
    prior's components. ``init``: ``(log weights, means, stds)`` to start from (e.g. an earlier
    fit, to continue it) instead of the box's uniform proposal and k-means. ``candidates_out``: a
    folder where each round's candidates are kept (``round<r>.npz``: ``z``, ``log_r``,
    ``log_lik``, the rows of the units' windows in ``data`` and the fit EM started from), to
    study EM on them without solving again (``load_candidates``)."""
    cfg = config or EmpiricalPriorConfig()
    mc = model.config
    if mc.decoder != "identity" or mc.latent_prior != "mixture":
        raise ValueError(f"an empirical prior is fitted for decoder 'identity' and latent_prior 'mixture', this model has "
                         f"{mc.decoder!r} and {mc.latent_prior!r}")
    g = generator or torch.Generator().manual_seed(0)
    sc, K, h = model.scenario, mc.prior_components, mc.latent_dim
    if cfg.min_start:
        late = data.start >= cfg.min_start
        if not late.any():
            raise ValueError(f"no window starts at step {cfg.min_start} or later (latest: {int(data.start.max())})")
        data = data.subset(late)
    P = cfg.episode_windows
    groups = episode_window_rows(data, P) if P else np.arange(len(data))[:, None]  # (units, windows per unit)
    order = torch.randperm(len(groups), generator=g).numpy()
    i, n = cfg.shard
    if n > 1:  # this part's units, and a candidate stream of its own
        order = order[i::n]
        if len(order) == 0:
            raise ValueError(f"shard {cfg.shard}: no unit of {len(groups)} in this part")
        g = torch.Generator().manual_seed(int(torch.randint(2**62, (1,), generator=g)) + i)
    blocks, feature_blocks = player_blocks(sc) if cfg.adapt_blocks == "players" else (None, None)
    if not blocks:  # no player with hidden parameters and features of its own: the joint adaptation
        blocks, feature_blocks = None, None
    fit, rounds = None, []
    if init is not None:
        fit = tuple(torch.as_tensor(t, dtype=torch.float64) for t in init)
        if fit[0].shape != (K,) or fit[1].shape != (K, h) or fit[2].shape != (K, h):
            raise ValueError(f"init must be log weights ({K},), means and stds ({K}, {h}); got {[tuple(t.shape) for t in fit]}")
    for r in range(cfg.rounds):
        units = order[(r * cfg.windows) % len(order):][: cfg.windows]
        if len(units) < cfg.windows:  # wrap around a small dataset
            units = np.concatenate([units, order[: cfg.windows - len(units)]])
        units = np.sort(units)
        sub = data.subset(groups[units].reshape(-1))  # unit n's windows: rows n P' .. n P' + P' - 1
        N, S, Pw = len(units), cfg.candidates, groups.shape[1]
        moments = None
        if proposal is not None:
            pm, ps = encoder_proposal(proposal, model, torch.as_tensor(sub.windows), cfg.proposal_samples, cfg.proposal_widen, g,
                                      torch.as_tensor(sub.before), sc.known_parameters(torch.as_tensor(sub.theta)))
            moments = episode_moments(pm.view(N, Pw, -1), ps.view(N, Pw, -1), cfg.episode_proposal)
        known = sc.known_parameters(torch.as_tensor(sub.theta, dtype=torch.float64))
        before = torch.as_tensor(sub.before, dtype=torch.float64)
        windows = torch.as_tensor(sub.windows, dtype=torch.float64)

        def add_noise(windows):
            scale = math.sqrt(mc.likelihood_variance) * model.feature_std.double()
            return windows + scale * torch.randn(windows.shape, generator=g, dtype=torch.float64)

        def unit_log_likelihood(z, prediction=None):  # one parameter vector per unit: its windows' likelihoods multiply
            with torch.no_grad():
                theta_h = model.decode(z.to(model.box_low.dtype)).double()
            theta_w = theta_h.repeat_interleave(Pw, 0)  # each unit's candidates for each of its windows
            if blocks is None:
                return log_likelihood(model, theta_w, windows, before, known, cfg.batch, prediction=prediction).view(N, Pw, -1).sum(1)
            ll, parts = log_likelihood(model, theta_w, windows, before, known, cfg.batch, prediction=prediction,
                                       feature_blocks=feature_blocks)
            return ll.view(N, Pw, -1).sum(1), parts.view(N, Pw, *parts.shape[1:]).sum(1)

        newton, newton_solves = None, [0]
        if cfg.adapt_method == "gauss_newton":

            def unit_residuals(z):  # windows late-bound: the noisy ones where noise is added below
                newton_solves[0] += z.shape[0] * z.shape[1] * Pw
                return episode_residuals(model, windows, before, known, Pw, cfg.batch)(z)

            newton = model_newton_adapter(model, unit_residuals, fit, cfg.proposal_widen, cfg.std_floor, cfg.newton_iterations,
                                          cfg.newton_differences)
        t0 = time.perf_counter()
        pilot = None
        if cfg.pilot_candidates:  # each unit's first Gaussian from a cheaper prediction's candidates (prior_proposals)
            if cfg.noisy_windows:
                windows = add_noise(windows)
            zp, log_rp, llp, pilot_moments, blp = staged_candidates(
                N, stage_sizes(cfg.pilot_candidates, cfg.pilot_stages), h, cfg, g, fit, moments,
                lambda z: unit_log_likelihood(z, cfg.pilot_prediction), blocks=blocks)
            moments = adapted_moments(zp, log_rp, llp, fit, previous_stds(zp, pilot_moments[-1], cfg.std_floor), cfg, blp, blocks)
            pilot = {"candidates": cfg.pilot_candidates, "stages": cfg.pilot_stages, "prediction": cfg.pilot_prediction,
                     "best_log_likelihood_per_window": float(llp.amax(-1).median() / Pw),
                     "seconds": time.perf_counter() - t0}
        sizes = stage_sizes(S, cfg.adapt_stages)
        first = None
        if cfg.noisy_windows and pilot is None:  # the noise after the first stage's draws: the plain rounds' order
            first = draw_candidates(N, sizes[0], h, cfg, g, fit, moments)
            windows = add_noise(windows)
        z, log_r, ll, _, _ = staged_candidates(N, sizes, h, cfg, g, fit, moments, unit_log_likelihood, first, blocks, newton)
        seconds = time.perf_counter() - t0
        if fit is None:  # start: k-means of the windows' posterior means under the uniform prior
            w = torch.softmax(torch.where(torch.isfinite(ll), ll, torch.full_like(ll, -math.inf)), -1)
            ok = torch.isfinite(ll).any(-1)
            means = (w[..., None] * z).sum(1)[ok]
            fit = kmeans_start(means, K, cfg.std_floor,
                               torch.Generator().manual_seed(int(torch.randint(2**31, (1,), generator=g))))
        if candidates_out is not None:
            save_candidates(Path(candidates_out) / f"round{r}.npz", z, log_r, ll, groups[units], fit, mc.prediction)
        ess_start = median_effective_sample_size(z, log_r, ll, fit)
        fit, trace = em_fit(z, log_r, ll, fit, cfg.iterations, cfg.std_floor)
        rounds.append({"round": r, "windows": N * Pw, "episodes": N if P else None, "window_starts": [int(sub.start.min()), int(sub.start.max())],
                       "candidates": S, "stages": sizes, "pilot": pilot, "adapt_method": cfg.adapt_method,
                       "newton_solves": newton_solves[0], "seconds_solves": seconds,
                       "converged_percent": float(100 * torch.isfinite(ll).double().mean()),
                       "median_effective_sample_size": median_effective_sample_size(z, log_r, ll, fit),
                       "median_effective_sample_size_at_start": ess_start,
                       "mean_log_likelihood_per_window": trace[-1], "em_trace": trace[:: max(1, len(trace) // 10)],
                       "weights": fit[0].exp().tolist(), "means": fit[1].tolist(), "stds": fit[2].tolist()})
    model.set_latent_prior(*fit)
    return {"config": dataclasses.asdict(cfg), "rounds": rounds,
            "prior": {"weights": fit[0].exp().tolist(), "means": fit[1].tolist(), "stds": fit[2].tolist()}}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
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
                         "keeps all their candidates (each under its own proposal) instead of the first file's")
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
                         "the prediction (gauss_newton: 2 h + 1 more predictions per window and stage)")
    ap.add_argument("--newton-iterations", type=int, default=d["newton_iterations"],
                    help="with --adapt-method gauss_newton: steps per adaptation, each kept where it improves the "
                         "unit's best point (search points, not candidates)")
    ap.add_argument("--newton-differences", choices=DIFFERENCES, default=d["newton_differences"],
                    help="with --adapt-method gauss_newton: the Jacobian by central (2 h + 1 predictions per window and "
                         "step) or forward differences (h + 1)")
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
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from .train import feature_statistics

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
                                                                 "adapt_stages", "adapt_shrink", "adapt_blocks", "adapt_method", "newton_iterations", "newton_differences", "stage_density", "pilot_candidates",
                                                                 "pilot_stages", "pilot_prediction")},
                               noisy_windows=args.noisy_windows, shard=tuple(args.shard))
    t0 = time.perf_counter()
    if args.from_candidates:
        if args.init_prior is not None or tuple(args.shard) != (0, 1):
            raise SystemExit("--from-candidates refits from the candidate files' own start on all their units: "
                             "--init-prior and --shard do not apply")
        record = refit_from_candidates(model, args.from_candidates, args.iterations, cfg.std_floor, args.merge_repeated)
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
