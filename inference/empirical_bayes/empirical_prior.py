"""An empirical-Bayes prior: a mixture fitted to the training windows' marginal likelihood by Monte Carlo EM.

The paper's VAE learns its prior through the ELBO, a bound that is loose where a Gaussian
``q`` cannot follow the model's posterior, and whose optimum trades marginal likelihood for
posteriors easy to fit (``docs/inference.md``: the intersection's learned prior explains held-out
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
(``prior_candidates``), summaries of a fitted prior (``prior_summaries``), the Gauss-Newton
stages (``prior_newton``) and the command line (``empirical_prior_cli``).

The encoder is then trained on the ELBO with that prior fixed (``train --init <this file>
--decoder identity --latent-prior mixture --freeze-decoder``).

    python -m bayes_inverse.inference.empirical_bayes --dataset data/intersection.npz \\
        --out runs/intersection_eb/prior.pt [--windows 300] [--candidates 300] [--rounds 3]
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset

from ..refinement import log_likelihood
from ..vae import PREDICTIONS, StructuredVAE
from .prior_candidates import load_candidates, refit_from_candidates, save_candidates, window_digests  # noqa: F401 (re-exported)
from .prior_em import candidate_log_weights, em_fit, log_gauss, median_effective_sample_size  # noqa: F401 (re-exported)
from .prior_factors import Factors, player_factors, tie_mixture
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

Tensor = torch.Tensor
#: how a fit's later stages adapt (``EmpiricalPriorConfig.adapt_method``)
ADAPT_METHODS = ("moments", "gauss_newton")
#: the prior's structure (``EmpiricalPriorConfig.prior_factors``)
PRIOR_FACTORS = ("joint", "players")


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
    #: are nearly noiseless (``research/residual_at_truth.py``); against a noisy observation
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
    #: skip this many of the part's units (in the seed's order) before round 0: a later fit
    #: over the units an earlier one with the same seed, shard and ``windows`` did not reach
    skip_units: int = 0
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
    #: the prior's structure: ``"joint"``, ``K`` free components, or ``"players"``, a product
    #: over the players with hidden parameters of ``C``-mode mixtures (``K = C^players`` tied
    #: components; ``prior_factors``), for players drawn independently
    prior_factors: str = "joint"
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
        if self.prior_factors not in PRIOR_FACTORS:
            raise ValueError(f"prior_factors must be one of {PRIOR_FACTORS}, got {self.prior_factors!r}")
        if self.adapt_method == "gauss_newton" and self.adapt_blocks != "joint":
            raise ValueError("adapt_method 'gauss_newton' adapts every coordinate at once; it takes adapt_blocks 'joint'")
        if self.stage_density not in ("mixture", "own"):
            raise ValueError(f"stage_density must be 'mixture' or 'own', got {self.stage_density!r}")
        if not (isinstance(self.skip_units, int) and self.skip_units >= 0):
            raise ValueError(f"skip_units must be an integer >= 0, got {self.skip_units!r}")
        i, n = self.shard
        if not (isinstance(i, int) and isinstance(n, int) and 0 <= i < n):
            raise ValueError(f"shard must be (i, n) with 0 <= i < n, got {self.shard}")


def fit_windows(data: WindowDataset, min_start: int = 0) -> WindowDataset:
    """The windows a fit with ``min_start`` (``EmpiricalPriorConfig.min_start``) scores, whose
    rows its candidate files index: those of ``data`` starting at step ``min_start`` or later
    (``data`` itself for 0). ``ValueError`` if none does."""
    if not min_start:
        return data
    late = data.start >= min_start
    if not late.any():
        raise ValueError(f"no window starts at step {min_start} or later (latest: {int(data.start.max())})")
    return data.subset(late)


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


def prior_factors_of(model: StructuredVAE, structure: str) -> Factors | None:
    """The ties of ``model``'s mixture prior for ``EmpiricalPriorConfig.prior_factors``: none
    for ``"joint"``; for ``"players"`` one block per player with hidden parameters
    (``player_blocks``), each of ``C`` modes with ``C^players`` the model's components."""
    if structure not in PRIOR_FACTORS:
        raise ValueError(f"prior_factors must be one of {PRIOR_FACTORS}, got {structure!r}")
    if structure == "joint":
        return None
    blocks, _ = player_blocks(model.scenario)
    h = model.config.latent_dim
    if sorted(i for b in blocks for i in b) != list(range(h)):
        raise ValueError(f"prior_factors 'players' needs every hidden parameter to belong to a player with features of "
                         f"its own; {model.scenario.name}'s players cover {blocks} of {h}")
    return player_factors(blocks, model.config.prior_components, h)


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
    if mc.feature_variances:
        raise ValueError("an empirical prior is fitted with the scalar likelihood_variance; this model has feature_variances")
    if mc.decoder != "identity" or mc.latent_prior != "mixture":
        raise ValueError(f"an empirical prior is fitted for decoder 'identity' and latent_prior 'mixture', this model has "
                         f"{mc.decoder!r} and {mc.latent_prior!r}")
    g = generator or torch.Generator().manual_seed(0)
    sc, K, h = model.scenario, mc.prior_components, mc.latent_dim
    data = fit_windows(data, cfg.min_start)
    P = cfg.episode_windows
    groups = episode_window_rows(data, P) if P else np.arange(len(data))[:, None]  # (units, windows per unit)
    order = torch.randperm(len(groups), generator=g).numpy()
    i, n = cfg.shard
    if n > 1:  # this part's units, and a candidate stream of its own
        order = order[i::n]
        if len(order) == 0:
            raise ValueError(f"shard {cfg.shard}: no unit of {len(groups)} in this part")
        g = torch.Generator().manual_seed(int(torch.randint(2**62, (1,), generator=g)) + i)
    factors = prior_factors_of(model, cfg.prior_factors)
    blocks, feature_blocks = player_blocks(sc) if cfg.adapt_blocks == "players" else (None, None)
    if not blocks:  # no player with hidden parameters and features of its own: the joint adaptation
        blocks, feature_blocks = None, None
    fit, rounds = None, []
    if init is not None:
        fit = tuple(torch.as_tensor(t, dtype=torch.float64) for t in init)
        if fit[0].shape != (K,) or fit[1].shape != (K, h) or fit[2].shape != (K, h):
            raise ValueError(f"init must be log weights ({K},), means and stds ({K}, {h}); got {[tuple(t.shape) for t in fit]}")
    for r in range(cfg.rounds):
        units = order[(cfg.skip_units + r * cfg.windows) % len(order):][: cfg.windows]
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
        if factors is not None:  # EM's start, and the ESS at it, with the ties
            fit = tie_mixture(factors, fit, cfg.std_floor)
        if candidates_out is not None:
            save_candidates(Path(candidates_out) / f"round{r}.npz", z, log_r, ll, groups[units], fit, mc.prediction,
                            window_digests(windows, N))
        ess_start = median_effective_sample_size(z, log_r, ll, fit)
        fit, trace = em_fit(z, log_r, ll, fit, cfg.iterations, cfg.std_floor, factors)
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


if __name__ == "__main__":
    raise SystemExit("the empirical-Bayes fit's command line is `python -m bayes_inverse.inference.empirical_bayes` (see --help)")
