"""Where the empirical-Bayes fit's candidates come from: its proposals and their densities.

A round of ``empirical_prior.fit_empirical_prior`` draws candidate latents per unit (a window,
or an episode's windows) from a proposal ``r`` and weighs each by ``pi(z) p(y | z) / r(z)``:

- the base proposal: the box's uniform distribution (``z = atanh(u)``), or the previous fit with
  its standard deviations times ``widen`` and a ``defensive`` share of the uniform one;
- with per-unit moments (a Gaussian per unit: a trained model's amortized posterior,
  ``encoder_proposal``, below, or an adapted stage, below) a ``proposal_share`` of the
  candidates from those Gaussians.

Adaptive stages (``EmpiricalPriorConfig.adapt_stages = T > 1``): the candidates of a round are
drawn in ``T`` stages. After each stage every unit's candidates so far, weighed under the
round's start prior (``adapted_moments``), give that unit a Gaussian for the next stage: their
weighted mean, and their weighted standard deviation times ``proposal_widen``, but no less
than ``adapt_shrink`` times the unit's previous Gaussian's (so that a stage whose weights sit
on one candidate narrows the proposal step by step instead of collapsing it). Where posteriors
are far sharper than any fixed proposal (the 4-player scenario: six hidden parameters, median
effective sample size 2-3 of 200), the later stages' candidates land where each unit's
posterior is. Every candidate's density is then the stages' mixture weighted by their sizes
(``mixture_log_density_of_stages``; the deterministic-mixture, or balance-heuristic, weights of
multiple importance sampling, as in adaptive multiple importance sampling, Cornuet et al.,
2012), so all stages' candidates count in EM (``staged_candidates``). That weighting has the
lowest variance, but because a later stage's Gaussian depends on the earlier candidates, the
estimates it gives are consistent, not unbiased: at a few candidates per stage they run a few
per cent low (a 1-D check, ``test_staged_candidates_estimate_the_marginal_likelihood``: the
per-unit marginal likelihood 0.97x the truth at 3 stages of 8; own densities 0.998x). ``stage_density = "own"`` weighs each candidate by its own stage's
proposal alone instead (fixed given the earlier stages, so each stage's estimate, and their
size-weighted sum, is unbiased), at a higher variance where the stages differ.

A pilot (``EmpiricalPriorConfig.pilot_candidates > 0``): before a round's stages, each unit's
first Gaussian is adapted (as above) from pilot candidates scored by a cheaper prediction of
the same observation model (``pilot_prediction``, the open-loop equilibrium: one solve per
window where a closed-loop rollout costs one per step). The pilot's candidates only place the
proposal; they are independent of the round's candidates and do not enter EM, so the round's
importance weights stay exact whatever the pilot's prediction gets wrong.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import torch

from ..latent_prior import shared_mixture_log_density
from ..vae import StructuredVAE

Tensor = torch.Tensor
#: ``|u| < 1 - U_EDGE`` for the box's uniform latents ``atanh(u)``
U_EDGE = 1e-6
#: how ``episode_moments`` makes an episode's Gaussian from its windows'
EPISODE_PROPOSALS = ("narrowest", "product")
#: how adapted stages weigh each coordinate (``EmpiricalPriorConfig.adapt_blocks``)
ADAPT_BLOCKS = ("joint", "players")


def box_uniform_log_density(z: Tensor) -> Tensor:
    """Log density of ``z = atanh(u)``, ``u`` uniform on ``(-1, 1)^h``: ``sum log((1 - tanh^2 z) / 2)``,
    as ``2 log sech z - log 2`` with ``log sech z = log 2 - |z| - log1p(exp(-2 |z|))`` (finite far out)."""
    a = z.abs()
    return (2 * (math.log(2) - a - torch.log1p(torch.exp(-2 * a))) - math.log(2)).sum(-1)


def proposal_log_density(z: Tensor, cfg, fit: tuple[Tensor, Tensor, Tensor] | None = None,
                         moments: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """The log density ``(n, s)`` at candidates ``z (n, s, h)`` of the proposal ``draw_candidates``
    draws from with the same ``cfg`` (``EmpiricalPriorConfig``), ``fit`` and ``moments``."""
    base = box_uniform_log_density(z)
    if fit is not None:
        lw, m, sd = fit[0], fit[1], cfg.widen * fit[2]
        base = torch.logaddexp(math.log1p(-cfg.defensive) + shared_mixture_log_density(z, lw, m, sd),
                               math.log(cfg.defensive) + base)
    if moments is None:
        return base
    pm, ps = (t[:, None] for t in moments)
    log_e = torch.distributions.Normal(pm, ps).log_prob(z).sum(-1)
    return torch.logaddexp(math.log(cfg.proposal_share) + log_e, math.log1p(-cfg.proposal_share) + base)


def draw_candidates(n: int, s: int, h: int, cfg, generator: torch.Generator,
                    fit: tuple[Tensor, Tensor, Tensor] | None = None,
                    moments: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:
    """``s`` candidate latents ``(n, s, h)`` per unit and their proposal log density ``(n, s)``
    (``proposal_log_density``): the box's uniform distribution, or with ``fit`` that mixture's
    stds times ``widen`` with a ``defensive`` share of the uniform one; with ``moments`` (per-unit
    means and stds ``(n, h)``) a ``proposal_share`` of them from those Gaussians. The density is
    the whole mixture's, whatever part drew a candidate."""
    g = generator
    u = (2 * torch.rand(n, s, h, generator=g, dtype=torch.float64) - 1).clamp(-1 + U_EDGE, 1 - U_EDGE)
    z = torch.atanh(u)
    if fit is not None:  # the previous fit widened, with a defensive share of the box's uniform
        lw, m, sd = fit[0], fit[1], cfg.widen * fit[2]
        comp = torch.multinomial(lw.exp(), n * s, replacement=True, generator=g).view(n, s)
        zq = m[comp] + sd[comp] * torch.randn(n, s, h, generator=g, dtype=torch.float64)
        from_q = torch.rand(n, s, generator=g, dtype=torch.float64) >= cfg.defensive
        z = torch.where(from_q[..., None], zq, z)
    if moments is not None:
        pm, ps = (t[:, None] for t in moments)
        ze = pm + ps * torch.randn(n, s, h, generator=g, dtype=torch.float64)
        z = torch.where((torch.rand(n, s, generator=g, dtype=torch.float64) < cfg.proposal_share)[..., None], ze, z)
    return z, proposal_log_density(z, cfg, fit, moments)


def stage_sizes(candidates: int, stages: int) -> list[int]:
    """The candidates per stage: ``candidates`` split into ``stages`` near-equal parts, larger first."""
    if not 1 <= stages <= candidates:
        raise ValueError(f"stages must be in [1, candidates = {candidates}], got {stages}")
    q, r = divmod(candidates, stages)
    return [q + (t < r) for t in range(stages)]


def mixture_log_density_of_stages(z: Tensor, cfg, fit, stage_moments: list, sizes: list[int]) -> Tensor:
    """``log sum_t (S_t / S) r_t(z)`` ``(n, s)`` at candidates ``z (n, s, h)``: the density of the
    stages' proposals (``fit`` and per-stage ``moments``, ``None`` for a stage without) mixed in
    proportion to their sizes ``S_t`` (module docstring)."""
    total = sum(sizes)
    parts = [math.log(s_t / total) + proposal_log_density(z, cfg, fit, m) for s_t, m in zip(sizes, stage_moments)]
    return torch.logsumexp(torch.stack(parts), 0)


def adapted_moments(z: Tensor, log_r: Tensor, log_lik: Tensor, fit, previous_std: Tensor, cfg,
                    block_log_lik: Tensor | None = None, blocks: list[list[int]] | None = None) -> tuple[Tensor, Tensor]:
    """Each unit's Gaussian for the next stage (module docstring) from its candidates ``z (n, s,
    h)`` so far, their proposal and observation log densities ``(n, s)`` and the unit's previous
    Gaussian's stds ``(n, h)``: the candidates weighed by ``pi(z) p(y | z) / r(z)``, ``pi`` the
    ``fit`` mixture (the box's uniform distribution where ``fit`` is None); their weighted mean,
    and their weighted std times ``proposal_widen`` but at least ``adapt_shrink`` times
    ``previous_std``. A unit with no finite weight keeps the mean of its candidates and its
    previous stds.

    ``blocks`` (lists of latent coordinates, e.g. each human's: ``player_blocks``) with
    ``block_log_lik (n, s, len(blocks))`` (the part of each candidate's log-likelihood that is
    the block's own players' features): each block's coordinates are adapted with the weights
    ``pi(z) p_b(y | z) / r(z)`` of that part alone, the other coordinates with the whole
    likelihood's. Where each player's features depend mostly on its own parameters, a block's
    weights are those of a problem of its own few coordinates, with far more effective
    candidates than the joint ones (which in many dimensions sit on one candidate). Only where
    the next stage draws changes; every candidate's weight in EM is still its whole
    likelihood's."""
    log_pi = box_uniform_log_density(z) if fit is None else shared_mixture_log_density(z, *fit)
    good = torch.isfinite(log_lik) & torch.isfinite(log_r)

    def moments_of(log_lik_part: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        lw = torch.where(good, log_pi + log_lik_part - log_r, torch.full_like(log_lik, -math.inf))
        ok = torch.isfinite(lw).any(-1, keepdim=True)
        w = torch.where(ok, torch.softmax(torch.where(ok, lw, torch.zeros_like(lw)), -1), torch.full_like(lw, 1 / lw.shape[-1]))
        mean = (w[..., None] * z).sum(1)
        return mean, ((w[..., None] * (z - mean[:, None]) ** 2).sum(1)).sqrt(), ok

    mean, std, ok = moments_of(log_lik)
    if blocks:
        if block_log_lik is None or block_log_lik.shape != (*log_lik.shape, len(blocks)):
            raise ValueError(f"blocks need block_log_lik of shape {(*log_lik.shape, len(blocks))}, got "
                             f"{None if block_log_lik is None else tuple(block_log_lik.shape)}")
        mean, std = mean.clone(), std.clone()
        for b, coords in enumerate(blocks):
            m_b, s_b, ok_b = moments_of(block_log_lik[..., b])  # -inf where the solve failed, as log_lik
            use = ok_b & ok
            mean[:, coords] = torch.where(use, m_b[:, coords], mean[:, coords])
            std[:, coords] = torch.where(use, s_b[:, coords], std[:, coords])
    std = torch.maximum(cfg.proposal_widen * std, cfg.adapt_shrink * previous_std)
    return mean, torch.where(ok, std, previous_std)


def player_blocks(scenario) -> tuple[list[list[int]], list[list[int]]]:
    """Per player with hidden parameters and observed features (``scenario.hidden_keys`` and
    ``scenario.observed`` named ``<player>.<entry>``): its hidden parameters' positions in the
    hidden vector and its features' columns in a window, as two lists of index lists in the
    order of ``hidden_keys`` (for ``adapted_moments``' blocks)."""
    hidden_at = {j: i for i, j in enumerate(scenario.hidden_indices)}
    features = [c.name.split(".")[0] for c in scenario.observed]
    owners: dict[str, list[int]] = {}
    for key in scenario.hidden_keys:
        owners.setdefault(key.split(".")[0], []).extend(hidden_at[j] for j in scenario.game.parameters.indices([key]))
    hidden_blocks, feature_blocks = [], []
    for owner, coords in owners.items():
        cols = [i for i, f in enumerate(features) if f == owner]
        if cols:
            hidden_blocks.append(coords)
            feature_blocks.append(cols)
    return hidden_blocks, feature_blocks


def previous_stds(z: Tensor, moments: tuple[Tensor, Tensor] | None, floor: float = 1e-3) -> Tensor:
    """The stds ``(n, h)`` an adapted Gaussian is floored by (``adapt_shrink`` times these): the
    last stage's Gaussian's, or where that stage had none (the base proposal) the spread of the
    candidates ``z (n, s, h)`` so far (1 for a single candidate)."""
    if moments is not None:
        return moments[1]
    if z.shape[1] < 2:
        return torch.ones(z.shape[0], z.shape[2], dtype=z.dtype)
    return z.std(1).clamp(min=floor)


def best_candidates(z: Tensor, log_lik: Tensor, fit) -> Tensor:
    """Each unit's candidate ``(n, h)`` of the largest ``log pi(z) + log p(y | z)`` among ``z (n,
    s, h)`` (``pi``: the ``fit`` mixture, or the box's uniform density); the first candidate
    where none has a finite likelihood."""
    log_pi = box_uniform_log_density(z) if fit is None else shared_mixture_log_density(z, *fit)
    score = torch.where(torch.isfinite(log_lik), log_pi + log_lik, torch.full_like(log_lik, -math.inf))
    return z[torch.arange(z.shape[0]), score.argmax(-1)]


def staged_candidates(n: int, sizes: list[int], h: int, cfg, generator: torch.Generator, fit, moments,
                      unit_log_likelihood: Callable[[Tensor], Tensor | tuple[Tensor, Tensor]],
                      first: tuple[Tensor, Tensor] | None = None, blocks: list[list[int]] | None = None,
                      newton: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]] | None = None
                      ) -> tuple[Tensor, Tensor, Tensor, list, Tensor | None]:
    """Candidates ``(n, sum(sizes), h)`` drawn in stages of ``sizes`` (module docstring), the
    first from ``fit`` and ``moments`` (``draw_candidates``), each later one from the Gaussians
    ``adapted_moments`` gives on all candidates so far; with their proposal log density (the
    stages' mixture, or with ``cfg.stage_density == "own"`` each one's own stage's) and their
    observation log-likelihoods ``(n, S)`` (``unit_log_likelihood(z (n, s, h))``), and
    the stages' moments (the first is ``moments``). ``first``: the first stage's candidates and
    density, already drawn so (``draw_candidates`` with the same arguments). ``blocks``: the
    stages adapt each block of coordinates to its own part of the likelihood
    (``adapted_moments``); ``unit_log_likelihood`` then returns the log-likelihoods and their
    blocks' parts ``(n, s, len(blocks))``, and so does the last result (``None`` without
    ``blocks``). ``newton``: each later stage's Gaussians from ``newton(best, previous_std)``
    instead (``prior_newton.newton_adapter``: a Gauss-Newton step from each unit's
    ``best_candidates``), not from the weighted moments."""
    if newton is not None and blocks is not None:
        raise ValueError("Gauss-Newton stages adapt every coordinate at once: give newton or blocks, not both")
    def score(z):
        out = unit_log_likelihood(z)
        return out if blocks is not None else (out, None)

    z, log_r = first if first is not None else draw_candidates(n, sizes[0], h, cfg, generator, fit, moments)
    ll, bl = score(z)
    stage_moments = [moments]
    for t in range(1, len(sizes)):
        previous = previous_stds(z, stage_moments[-1], cfg.std_floor)
        if newton is not None:
            stage_moments.append(newton(best_candidates(z, ll, fit), previous))
        else:
            stage_moments.append(adapted_moments(z, log_r, ll, fit, previous, cfg, bl, blocks))
        z_t, log_r_t = draw_candidates(n, sizes[t], h, cfg, generator, fit, stage_moments[-1])
        ll_t, bl_t = score(z_t)
        z, ll = torch.cat([z, z_t], 1), torch.cat([ll, ll_t], 1)
        bl = None if bl is None else torch.cat([bl, bl_t], 1)
        if cfg.stage_density == "own":
            log_r = torch.cat([log_r, log_r_t], 1)
        else:
            log_r = mixture_log_density_of_stages(z, cfg, fit, stage_moments, sizes[: t + 1])
    return z, log_r, ll, stage_moments, bl


def latents_inside(model: StructuredVAE, theta_h: Tensor) -> Tensor:
    """``model.latent_of`` of hidden parameters ``(..., h)``, those on or beyond the box's faces
    moved inside by 1e-4 of its width (float64)."""
    low, span = model.box_low.double(), (model.box_high - model.box_low).double()
    inside = low + span * (1e-4 + (1 - 2e-4) * ((theta_h.double() - low) / span).clamp(0, 1))
    return model.latent_of(inside.to(model.box_low.dtype)).double()


def encoder_proposal(source: StructuredVAE, model: StructuredVAE, windows: Tensor, samples: int, widen: float,
                     generator: torch.Generator, before: Tensor | None = None,
                     theta_known: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Per window, a diagonal Gaussian in ``model``'s latent space moment-matched to ``samples``
    draws of ``source``'s amortized posterior (any decoder), its standard deviations times
    ``widen``: means and stds ``(N, h)``. A proposal close to each window's posterior where the
    box's uniform one or the prior are far from it (many hidden parameters, sharp posteriors).
    ``before``, ``theta_known``: the windows' start states and known parameters, for a
    ``source`` whose encoder takes them (``encoder_context``)."""
    from ..belief import Belief

    with torch.no_grad():
        z = latents_inside(model, Belief(source).posterior_samples(windows, samples, generator, before=before,
                                                                   theta_known=theta_known))
    return z.mean(1), widen * z.std(1).clamp(min=1e-3)


def episode_moments(mean: Tensor, std: Tensor, how: str = "narrowest") -> tuple[Tensor, Tensor]:
    """An episode's Gaussian ``(N, h)`` from its windows' ``(N, P, h)`` (``encoder_proposal``
    per window): ``"narrowest"``, the window's with the smallest volume (``sum log std``); or
    ``"product"``, the windows' Gaussians multiplied (precisions summed, means weighted by
    them). The episode's posterior is the prior times every window's likelihood, and each
    window's amortized posterior is the prior times that window's alone, so where the windows
    agree their product is near the episode's posterior, narrower than any one window's (it
    counts the prior ``P`` times, so it is too narrow where the prior, not the windows, decides:
    widen it, ``proposal_widen``)."""
    if mean.shape != std.shape or mean.dim() != 3:
        raise ValueError(f"mean and std must both be (episodes, windows, h), got {tuple(mean.shape)} and {tuple(std.shape)}")
    if how == "narrowest":
        i = std.log().sum(-1).argmin(-1)
        n = torch.arange(len(i))
        return mean[n, i], std[n, i]
    if how == "product":
        precision = std.pow(-2)
        total = precision.sum(1)
        return (precision * mean).sum(1) / total, total.rsqrt()
    raise ValueError(f"how must be one of {EPISODE_PROPOSALS}, got {how!r}")
