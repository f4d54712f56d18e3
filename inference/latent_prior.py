"""The VAE's latent prior: ``N(0, I)`` (the paper's) or a diagonal Gaussian mixture held in the model.

``LatentPrior`` is mixed into ``StructuredVAE``: it registers the mixture's buffers
(``prior_log_weights``, ``prior_means``, ``prior_stds``; ``VAEConfig.latent_prior = "mixture"``,
``prior_components``) and gives the prior's density (``log_prior``), its draws (``prior_latents``,
``draw_prior_latents``) and the setter of a fitted mixture (``set_latent_prior``; e.g.
``empirical_prior``). A normal prior's draws are the standard-normal draws themselves, so the
paper's models draw exactly as before.
"""
from __future__ import annotations

import math

import torch

from bayes_inverse import seeding

Tensor = torch.Tensor


class LatentPrior:
    """The latent prior's part of ``StructuredVAE`` (needs ``self.config``, a ``VAEConfig``)."""

    def _register_latent_prior(self) -> None:
        """The mixture's buffers (``N(0, I)`` until ``set_latent_prior``); none for a normal prior."""
        if self.config.latent_prior == "mixture":
            P, L = self.config.prior_components, self.config.latent_dim
            self.register_buffer("prior_log_weights", torch.full((P,), -math.log(P)))
            self.register_buffer("prior_means", torch.zeros(P, L))
            self.register_buffer("prior_stds", torch.ones(P, L))

    def log_prior(self, z: Tensor) -> Tensor:
        """``log p(z)`` of the latent prior at ``z (..., latent)``: ``(...)``."""
        if self.config.latent_prior == "normal":
            return (-0.5 * z**2 - 0.5 * math.log(2 * math.pi)).sum(-1)
        return shared_mixture_log_density(z, *(t.to(z) for t in (self.prior_log_weights, self.prior_means, self.prior_stds)))

    def prior_latents(self, eps: Tensor, u: Tensor | None = None) -> Tensor:
        """Latents of the prior from standard-normal draws ``eps (..., latent)`` and, for a mixture
        prior, uniform draws ``u (...)`` in ``[0, 1)`` that pick each draw's component (a normal
        prior ignores ``u``: its latents are ``eps``)."""
        if self.config.latent_prior == "normal":
            return eps
        if u is None or u.shape != eps.shape[:-1]:
            raise ValueError(f"a mixture prior needs one uniform draw per latent: u of shape {tuple(eps.shape[:-1])}, got "
                             f"{None if u is None else tuple(u.shape)}")
        cum = self.prior_log_weights.exp().cumsum(-1)[:-1].to(u)
        comp = (u[..., None] > cum).sum(-1)
        return self.prior_means.to(eps)[comp] + self.prior_stds.to(eps)[comp] * eps

    def draw_prior_latents(self, generator, batch: int, n: int) -> Tensor:
        """``(batch, n, latent)`` latents of the prior: standard-normal draws ``seeding.randn``, then
        (a mixture prior only) one uniform draw per latent for its component (``prior_latents``);
        ``generator``: a ``torch.Generator``, ``EpisodeStreams`` or ``None``. A normal prior draws
        exactly ``randn(batch, n, latent)``."""
        eps = seeding.randn(generator, batch, n, self.config.latent_dim)
        u = seeding.rand(generator, batch, n) if self.config.latent_prior == "mixture" else None
        return self.prior_latents(eps, u)

    def set_latent_prior(self, log_weights: Tensor, means: Tensor, stds: Tensor) -> None:
        """Set a mixture prior's components: ``log_weights (K,)``, ``means, stds (K, latent)``."""
        if self.config.latent_prior != "mixture":
            raise ValueError(f"set_latent_prior needs latent_prior 'mixture', this model's is {self.config.latent_prior!r}")
        K, L = self.config.prior_components, self.config.latent_dim
        log_weights, means, stds = (torch.as_tensor(t, dtype=torch.float32) for t in (log_weights, means, stds))
        if log_weights.shape != (K,) or means.shape != (K, L) or stds.shape != (K, L):
            raise ValueError(f"a prior of {K} components in {L} dimensions needs log_weights ({K},), means and stds ({K}, {L}); "
                             f"got {tuple(log_weights.shape)}, {tuple(means.shape)}, {tuple(stds.shape)}")
        if not (torch.isfinite(means).all() and (stds > 0).all() and torch.isfinite(stds).all()):
            raise ValueError("the prior's means must be finite and its stds positive and finite")
        w = log_weights.exp()
        if not (torch.isfinite(w).all() and abs(float(w.sum()) - 1) < 1e-4):
            raise ValueError(f"the prior's weights must sum to 1, got {w.tolist()}")
        self.prior_log_weights.copy_(torch.log(w / w.sum()))
        self.prior_means.copy_(means)
        self.prior_stds.copy_(stds)


def mixture_log_density(z: Tensor, log_w: Tensor, mu: Tensor, std: Tensor) -> Tensor:
    """``log q(z)`` of the diagonal Gaussian mixture ``(log_w (B, K), mu, std (B, K, L))`` at
    points ``z (B, S, L)``: ``(B, S)``."""
    d = (z[:, :, None] - mu[:, None]) / std[:, None]  # (B, S, K, L)
    comp = (-0.5 * d**2 - torch.log(std[:, None]) - 0.5 * math.log(2 * math.pi)).sum(-1)
    return torch.logsumexp(log_w[:, None] + comp, -1)


def shared_mixture_log_density(x: Tensor, log_w: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """``log sum_k w_k N(x; mean_k, diag std_k^2)`` of one diagonal Gaussian mixture ``(log_w (K,),
    mean, std (K, L))`` at points ``x (..., L)``: ``(...)``."""
    flat = x.reshape(1, -1, x.shape[-1])  # one "window" holding every point
    return mixture_log_density(flat, log_w[None], mean[None], std[None]).view(x.shape[:-1])
