"""Run-time refinement of the amortized posterior by importance sampling through the solver.

The structured VAE's posterior ``q(z | y)`` is amortized: one encoder pass, no game solved. It
is also measurably off the exact posterior of its own generative model (issue "inference
quality": too narrow, and biased where the decoder saturated). This module corrects it at
run time, as a separate method beside the plain amortized one, by self-normalized importance
sampling with ``q`` as the proposal:

    z_j ~ r(z | y) = (1 - a) q_c(z | y) + a N(0, I),        j = 1 .. S
    log w_j = log N(z_j; 0, I) + log p(y | d(z_j)) - log r(z_j | y)      (normalized over j)

``q_c`` is ``q`` with every component's standard deviation multiplied by ``widen`` (an
overconfident proposal is the failure mode of importance sampling; a wider one only costs
effective samples), and the prior share ``a`` keeps the weights bounded where ``q`` misses a
mode. ``log p(y | theta)`` is the VAE's own Gaussian observation model (the equilibrium's
window features, z-scored, variance ``likelihood_variance``), evaluated by one batched game
solve per proposal: the ``S`` proposals of all ``B`` windows are ``B * S`` independent games,
solved in chunks of ``batch``. Proposals whose solve did not converge get weight 0 (counted in
``WeightedPosterior.converged``). The target is the model's posterior under its *learned*
prior ``N(0, I)`` pushed through the decoder, so the refinement removes the encoder's error,
not the prior's. (A model with a mixture latent prior, ``VAEConfig.latent_prior``, uses that
prior in place of ``N(0, I)``, as proposal share and as target.)

The result is a weighted sample set (``WeightedPosterior``); ``resample`` turns it into the
equal-weight samples that the belief interface uses (``Belief.posterior_samples``).
Randomness comes from a ``torch.Generator`` or ``EpisodeStreams`` (one stream per window, so
a window's refined posterior does not depend on the other windows of its batch).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from bayes_inverse.solver import SolverOptions

from bayes_inverse import seeding

from .vae import StructuredVAE, mixture_log_density

Tensor = torch.Tensor


@dataclass(frozen=True)
class RefinementConfig:
    """Settings of the importance-sampling refinement (module docstring).

    Attributes:
        proposals: game solves per window ``S``.
        widen: factor on the standard deviations of ``q``'s components in the proposal.
        prior_share: share ``a`` of the proposal's mass on the latent prior ``N(0, I)``.
        batch: games per solver call.
    """

    proposals: int = 128
    widen: float = 1.5
    prior_share: float = 0.1
    batch: int = 4096

    def __post_init__(self):
        if not isinstance(self.proposals, int) or self.proposals < 2:
            raise ValueError(f"RefinementConfig.proposals must be an integer >= 2, got {self.proposals!r}")
        if not self.widen > 0:
            raise ValueError(f"RefinementConfig.widen must be > 0, got {self.widen!r}")
        if not 0 <= self.prior_share <= 1:
            raise ValueError(f"RefinementConfig.prior_share must be in [0, 1], got {self.prior_share!r}")
        if not isinstance(self.batch, int) or self.batch < 1:
            raise ValueError(f"RefinementConfig.batch must be a positive integer, got {self.batch!r}")


@dataclass
class WeightedPosterior:
    """Weighted posterior samples of the hidden parameters of ``B`` windows."""

    samples: Tensor  #: (B, S, h) hidden parameters of the proposals
    weights: Tensor  #: (B, S) normalized importance weights (rows sum to 1)
    log_likelihood: Tensor  #: (B, S) the observation model's log-likelihood (-inf where the solve failed)
    converged: Tensor  #: (B, S) bool, the proposals whose game solve converged

    @property
    def effective_sample_size(self) -> Tensor:
        """Kish's effective sample size ``1 / sum w^2`` per window ``(B,)``."""
        return 1.0 / (self.weights**2).sum(-1)

    def mean(self) -> Tensor:
        """Posterior mean ``(B, h)``."""
        return (self.weights[..., None] * self.samples).sum(1)

    def resample(self, n: int, generator=None) -> Tensor:
        """``(B, n, h)`` equal-weight samples, drawn with replacement by the weights."""
        idx = seeding.multinomial(generator, self.weights, n)  # (B, n)
        return self.samples.gather(1, idx[..., None].expand(-1, -1, self.samples.shape[-1]))


def proposal_log_density(z: Tensor, log_w: Tensor, mu: Tensor, std: Tensor, prior_share: float,
                         log_prior_fn=None) -> Tensor:
    """``log r(z | y)`` of the defensive mixture at ``z (B, S, L)`` for ``q``'s (widened)
    components ``log_w (B, K)``, ``mu, std (B, K, L)``: ``(B, S)``. ``log_prior_fn``: the latent
    prior's log density (default ``N(0, I)``; a model's ``log_prior``)."""
    if log_prior_fn is None:
        log_prior = (-0.5 * z**2 - 0.5 * math.log(2 * math.pi)).sum(-1)
    else:
        log_prior = log_prior_fn(z)
    if prior_share >= 1:
        return log_prior
    log_q = mixture_log_density(z, log_w, mu, std)
    if prior_share <= 0:
        return log_q
    return torch.logaddexp(math.log1p(-prior_share) + log_q, math.log(prior_share) + log_prior)


@torch.no_grad()
def refine_posterior(model: StructuredVAE, windows: Tensor, before: Tensor, theta_known: Tensor,
                     config: RefinementConfig | None = None, generator=None,
                     solver_options: SolverOptions | None = None) -> WeightedPosterior:
    """The importance-sampling refinement of ``q(z | y)`` (module docstring) for windows
    ``(B, W, F)`` observed from the states ``before (B, n)`` with known parameters
    ``theta_known (B, p)``."""
    cfg = config or RefinementConfig()
    windows = torch.as_tensor(windows)
    before = torch.as_tensor(before, dtype=torch.float64)
    theta_known = torch.as_tensor(theta_known, dtype=torch.float64)
    B = windows.shape[0]
    if before.shape[0] != B or theta_known.shape[0] != B:
        raise ValueError(f"windows, before and theta_known must have one row per window, got "
                         f"{B}, {before.shape[0]} and {theta_known.shape[0]}")
    log_w, mu, std = model.encode_mixture(windows.to(torch.float32), before, theta_known)
    log_w, mu, std = log_w.double(), mu.double(), cfg.widen * std.double()
    _, K, L = mu.shape
    S = cfg.proposals
    eps = seeding.randn(generator, B, S, L, dtype=torch.float64)
    u = seeding.rand(generator, B, S, dtype=torch.float64)
    from_prior = u < cfg.prior_share
    # the component of each q-proposal: a second uniform split of [prior_share, 1) by q's weights
    v = ((u - cfg.prior_share) / max(1 - cfg.prior_share, 1e-300)).clamp(0, 1)
    comp = (v[..., None] > log_w.exp().cumsum(-1)[:, None, :-1]).sum(-1)  # (B, S) in [0, K)
    pick = lambda t: t.gather(1, comp[..., None].expand(B, S, L))  # noqa: E731
    # a prior proposal's latent (a mixture prior's component by the rescaled uniform of [0, prior_share))
    z_prior = model.prior_latents(eps, (u / max(cfg.prior_share, 1e-300)).clamp(0, 1 - 1e-12))
    z = torch.where(from_prior[..., None], z_prior, pick(mu) + pick(std) * eps)
    theta_h = model.decode(z.to(model.box_low.dtype)).double()  # (B, S, h)
    log_lik = log_likelihood(model, theta_h, windows, before, theta_known, cfg.batch, solver_options)
    ok = torch.isfinite(log_lik)
    log_target = model.log_prior(z) + log_lik
    logw = log_target - proposal_log_density(z, log_w, mu, std, cfg.prior_share, model.log_prior)
    logw = torch.where(ok, logw, torch.full_like(logw, -math.inf))
    weights = torch.softmax(logw, -1)
    none = ~ok.any(-1)  # no proposal converged: equal weights, flagged by ``converged``
    weights = torch.where(none[:, None], torch.full_like(weights, 1.0 / S), weights)
    return WeightedPosterior(theta_h, weights, log_lik, ok)


@torch.no_grad()
def residuals(model: StructuredVAE, theta_h: Tensor, windows: Tensor, before: Tensor, theta_known: Tensor,
              batch: int = 4096, solver_options: SolverOptions | None = None,
              prediction: str | None = None) -> tuple[Tensor, Tensor]:
    """The observation model's residuals ``normalize(prediction) - normalize(window)`` ``(B, S,
    W, F)`` of ``S`` candidates ``theta_h (B, S, h)`` per window ``(B, W, F)`` (one game solve
    each, in calls of ``batch``; ``prediction`` as in ``log_likelihood``) and whether each is a
    prediction ``(B, S)`` (the solve converged and the residuals are finite)."""
    B, S, h = theta_h.shape
    flat = theta_h.reshape(B * S, h)
    rows = torch.arange(B).repeat_interleave(S)
    out = torch.empty(B * S, *windows.shape[1:], dtype=torch.float64)
    ok = torch.empty(B * S, dtype=torch.bool)
    for lo in range(0, B * S, batch):
        r = rows[lo : lo + batch]
        pred, sol = model.predict(flat[lo : lo + batch], before[r], theta_known[r], solver_options=solver_options,
                                  prediction=prediction)
        err = (model.normalize(pred) - model.normalize(windows[r].to(pred.dtype))).double()
        out[lo : lo + batch] = err
        ok[lo : lo + batch] = sol.converged & torch.isfinite(err).flatten(1).all(-1)
    return out.view(B, S, *windows.shape[1:]), ok.view(B, S)


@torch.no_grad()
def log_likelihood(model: StructuredVAE, theta_h: Tensor, windows: Tensor, before: Tensor, theta_known: Tensor,
                   batch: int = 4096, solver_options: SolverOptions | None = None, prediction: str | None = None,
                   feature_blocks: list[list[int]] | None = None) -> Tensor | tuple[Tensor, Tensor]:
    """The model's observation log-likelihood ``log p(y | theta)`` up to its constant, ``(B, S)``,
    of ``S`` candidates ``theta_h (B, S, h)`` per window ``(B, W, F)``: one game solve each
    (``model.predict``: the model's prediction horizon; ``prediction``: another prediction than
    the model's), in calls of ``batch`` games; ``-inf`` where the solve failed. With
    ``feature_blocks`` (lists of feature columns) also each block's part ``(B, S, len(blocks))``:
    the Gaussian's term of those columns alone, ``-||err_block||^2 / (2 s^2)`` (the robust
    model's broad component left out), ``-inf`` where the solve failed."""
    B, S, _ = theta_h.shape
    out = torch.empty(B, S, dtype=torch.float64)
    parts = None if feature_blocks is None else torch.empty(B, S, len(feature_blocks), dtype=torch.float64)
    step = max(1, batch // max(S, 1))  # windows per call: about ``batch`` games each
    for lo in range(0, B, step):
        sl = slice(lo, lo + step)
        err, ok = residuals(model, theta_h[sl], windows[sl], before[sl], theta_known[sl], batch, solver_options, prediction)
        ll = -model.negative_log_likelihood(err).double()
        ok = ok & torch.isfinite(ll)
        out[sl] = torch.where(ok, ll, torch.full_like(ll, -math.inf))
        if parts is not None:
            sq = torch.stack([(err[..., cols] ** 2).sum((-1, -2)) for cols in feature_blocks], -1)
            if model.config.feature_variances:
                v = model.variances.to(err)
                sq = torch.stack([(err[..., cols] ** 2 / v[cols]).sum((-1, -2)) for cols in feature_blocks], -1)
                part = -sq / 2
            else:
                part = -sq / (2 * model.config.likelihood_variance)
            parts[sl] = torch.where(ok[..., None] & torch.isfinite(part), part, torch.full_like(part, -math.inf))
    if parts is None:
        return out
    return out, parts
