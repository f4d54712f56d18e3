"""EM for the empirical-Bayes fit's mixture prior on fixed, importance-weighted candidates.

``empirical_prior`` (its module docstring, step 2) draws candidate latents per unit (a window or
an episode), scores each by the observation likelihood, and fits the diagonal Gaussian mixture
prior that maximizes the importance-sampling estimate of the units' marginal likelihood. With
the candidates fixed, that is EM: ``em_fit``. ``median_effective_sample_size`` says how many
candidates a unit's estimate rests on under a given prior.
"""
from __future__ import annotations

import math

import torch

from ..latent_prior import shared_mixture_log_density
from .prior_factors import Factors, factored_m_step, tie_mixture

Tensor = torch.Tensor


def log_gauss(x: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """``log N(x; mean_k, diag std_k^2)`` for ``x (..., h)``, ``mean, std (K, h)``: ``(..., K)``."""
    d = (x[..., None, :] - mean) / std
    return (-0.5 * d**2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)


def em_fit(cand: Tensor, log_r: Tensor, log_lik: Tensor, init: tuple[Tensor, Tensor, Tensor], iterations: int,
           std_floor: float, factors: Factors | None = None) -> tuple[tuple[Tensor, Tensor, Tensor], list[float]]:
    """EM for a diagonal Gaussian mixture prior on the importance-sampling estimate of the
    marginal likelihood (module docstring, step 2); candidates ``cand (N, S, h)`` with proposal
    and observation log densities ``log_r, log_lik (N, S)`` (``-inf``: a failed solve, weight 0),
    ``init = (log weights (K,), means (K, h), stds (K, h))``. Returns the fit and the mean
    log-likelihood per window before each iteration and after the last. ``factors``: the
    mixture is a product over blocks of coordinates (``prior_factors``; ``init`` is tied first
    with ``tie_mixture``) and each M-step keeps the ties."""
    if factors is not None:
        if len(factors.codes) != len(init[0]):
            raise ValueError(f"factors of {len(factors.codes)} joint components, init has {len(init[0])}")
        init = tie_mixture(factors, init, std_floor)
    log_w, mean, std = (t.clone() for t in init)
    ok = torch.isfinite(log_lik) & torch.isfinite(log_r)
    lik = torch.where(ok, log_lik - log_r, torch.full_like(log_lik, -math.inf))
    keep = torch.isfinite(lik).any(-1)  # windows with no converged candidate carry no information
    cand, lik = cand[keep], lik[keep]
    trace = []
    for _ in range(iterations):
        joint = log_w + log_gauss(cand, mean, std) + lik[..., None]  # (N, S, K)
        trace.append(float((torch.logsumexp(joint.flatten(1), -1) - math.log(cand.shape[1])).mean()))
        g = torch.softmax(joint.flatten(1), -1).view_as(joint)  # responsibilities over (j, k), per window
        if factors is not None:
            log_w, mean, std = factored_m_step(factors, g, cand, std_floor)
            continue
        nk = g.sum((0, 1)).clamp(min=1e-12)  # (K,)
        log_w = torch.log(nk / nk.sum())
        mean = torch.einsum("nsk,nsh->kh", g, cand) / nk[:, None]
        var = torch.einsum("nsk,nskh->kh", g, (cand[:, :, None] - mean) ** 2) / nk[:, None]
        std = var.sqrt().clamp(min=std_floor)
    final = log_w + log_gauss(cand, mean, std) + lik[..., None]
    trace.append(float((torch.logsumexp(final.flatten(1), -1) - math.log(cand.shape[1])).mean()))
    return (log_w, mean, std), trace


def candidate_log_weights(z: Tensor, log_r: Tensor, log_lik: Tensor, fit: tuple[Tensor, Tensor, Tensor]) -> Tensor:
    """``log pi(z) + log p(y | z) - log r(z)`` ``(N, S)`` of candidates ``z (N, S, h)`` under the
    mixture prior ``fit`` (unnormalized; failed solves: ``-inf``)."""
    return torch.where(torch.isfinite(log_lik), log_lik - log_r + shared_mixture_log_density(z, *fit),
                       torch.full_like(log_lik, -math.inf))


def median_effective_sample_size(z: Tensor, log_r: Tensor, log_lik: Tensor, fit: tuple[Tensor, Tensor, Tensor]) -> float:
    """The median over units of the effective sample size of their candidates ``z (N, S, h)``
    weighed by ``pi(z) p(y | z) / r(z)`` under the mixture prior ``fit`` (failed solves: weight 0)."""
    ess = 1.0 / (torch.softmax(candidate_log_weights(z, log_r, log_lik, fit), -1) ** 2).sum(-1)
    return float(ess[torch.isfinite(ess)].median())


