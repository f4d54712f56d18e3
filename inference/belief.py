"""Beliefs from a trained structured VAE: samples, clusters, MAP. No game is solved here.

- prior samples: ``theta_h = d(z)``, ``z ~ N(0, I)`` (or the model's mixture prior);
- posterior samples for a batch of windows: ``z ~ q(z | y)`` then ``d(z)`` (1000 per window
  by default; an encoder with ``encoder_context`` also takes each window's start state and
  known parameters); windows with fewer observed steps than the window needs (``valid < W``) get
  prior samples instead;
- ``kmeans``: batched k-means (k-means++ seeding, Lloyd iterations) over the samples of every
  window at once, cluster weights = shares of samples;
- MAP: the centre of the heaviest cluster (the paper's B-MAP).

Randomness comes from an explicit ``torch.Generator`` (same generator state, same samples) or
from ``EpisodeStreams`` (one generator per window, so a window's samples do not depend on the
other windows of the batch; ``bayes_inverse.seeding``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bayes_inverse import seeding

from .vae import StructuredVAE

Tensor = torch.Tensor


@dataclass
class Clusters:
    centers: Tensor  # (B, k, h)
    weights: Tensor  # (B, k), rows sum to 1
    labels: Tensor  # (B, S) cluster of every sample

    def heaviest(self) -> Tensor:
        """Centre of the heaviest cluster ``(B, h)``."""
        i = self.weights.argmax(-1)
        return self.centers[torch.arange(len(i)), i]


class Belief:
    """Sampling interface of a trained VAE (``model`` in eval mode; gradients off)."""

    def __init__(self, model: StructuredVAE, num_samples: int = 1000):
        self.model = model.eval()
        self.num_samples = num_samples
        self.scenario = model.scenario

    @torch.no_grad()
    def prior_samples(self, n: int | None = None, generator=None, batch: int | None = None) -> Tensor:
        """``(n, h)`` samples of the learned prior, or ``(batch, n, h)`` (with ``EpisodeStreams``
        as ``generator``, ``batch`` defaults to the number of streams)."""
        n = n or self.num_samples
        if batch is None and isinstance(generator, seeding.EpisodeStreams):
            batch = len(generator)
        z = self.model.draw_prior_latents(generator, 1 if batch is None else batch, n)
        return self.model.decode(z[0] if batch is None else z)

    @torch.no_grad()
    def posterior_samples(self, windows: Tensor, n: int | None = None, generator=None,
                          valid: Tensor | None = None, before: Tensor | None = None,
                          theta_known: Tensor | None = None) -> Tensor:
        """``(B, n, h)`` posterior samples for windows ``(B, W, F)``; rows with ``valid < W``
        (too few observations) get prior samples. ``before (B, n)`` and ``theta_known (B, p)``:
        the windows' start states and known parameters, needed by an encoder with
        ``encoder_context`` (``StructuredVAE.encode_mixture``)."""
        n = n or self.num_samples
        z, eps = q_latents(self.model, windows, n, generator, before, theta_known)
        B = z.shape[0]
        if valid is not None:
            short = torch.as_tensor(np.asarray(valid, dtype=np.float64)).reshape(-1) < self.scenario.window
            if short.shape[0] != B:
                raise ValueError(f"valid must hold one count per window ({B}), got {short.shape[0]}")
            if short.any():  # the prior's latents, from the same draws (a mixture's component by a second draw)
                u = seeding.rand(generator, B, n) if self.model.config.latent_prior != "normal" else None
                z = torch.where(short[:, None, None], self.model.prior_latents(eps, u), z)
        return self.model.decode(z)

    def clusters(self, samples: Tensor, k: int = 2, generator: torch.Generator | None = None, iterations: int = 20) -> Clusters:
        return kmeans(samples, k, generator=generator, iterations=iterations)

    def map_estimate(self, samples: Tensor, k: int = 2, generator: torch.Generator | None = None) -> Tensor:
        return self.clusters(samples, k, generator).heaviest()


@torch.no_grad()
def q_latents(model: StructuredVAE, windows: Tensor, n: int, generator=None, before: Tensor | None = None,
              theta_known: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """``(B, n, L)`` latents drawn from the amortized posterior ``q(z | y)`` of windows
    ``(B, W, F)`` (any number of components; ``before`` and ``theta_known`` as for
    ``StructuredVAE.encode_mixture``), and the standard-normal draws ``eps`` they were made from
    (``generator``: ``torch.Generator``, ``EpisodeStreams`` or ``None``)."""
    log_w, mu, std = model.encode_mixture(torch.as_tensor(windows, dtype=torch.float32), before, theta_known)  # (B, K), (B, K, L)
    B, K, L = mu.shape
    eps = seeding.randn(generator, B, n, L)
    if K == 1:
        return mu[:, :1] + std[:, :1] * eps, eps
    u = seeding.rand(generator, B, n)  # the component of each sample, then its Gaussian
    comp = (u[..., None] > log_w.exp().cumsum(-1)[:, None, :-1]).sum(-1)  # (B, n) in [0, K)
    pick = lambda t: t.gather(1, comp[..., None].expand(B, n, L))  # noqa: E731
    return pick(mu) + pick(std) * eps, eps


@torch.no_grad()
def kmeans(x: Tensor, k: int, generator=None, iterations: int = 20) -> Clusters:
    """Batched k-means on ``x: (B, S, h)``: k-means++ seeding, then Lloyd iterations
    (``generator``: a ``torch.Generator`` or ``EpisodeStreams``).

    Empty clusters keep their previous centre (weight 0).
    """
    if x.ndim != 3:
        raise ValueError(f"samples must have shape (B, S, h), got {tuple(x.shape)}")
    B, S, h = x.shape
    if not 1 <= k <= S:
        raise ValueError(f"k must be in [1, {S}], got {k}")
    ar = torch.arange(B)
    first = seeding.randint(generator, B, S)
    centers = [x[ar, first]]
    d2 = ((x - centers[0][:, None]) ** 2).sum(-1)
    for _ in range(1, k):
        p = d2 / d2.sum(-1, keepdim=True).clamp(min=1e-30)
        p = torch.where(torch.isfinite(p) & (p.sum(-1, keepdim=True) > 0), p, torch.full_like(p, 1.0 / S))
        nxt = seeding.multinomial(generator, p)
        centers.append(x[ar, nxt])
        d2 = torch.minimum(d2, ((x - centers[-1][:, None]) ** 2).sum(-1))
    C = torch.stack(centers, 1)  # (B, k, h)
    moving = torch.ones(B, dtype=torch.bool)  # per row: a row stops when its own centres settle
    for _ in range(iterations):
        labels = torch.cdist(x, C).argmin(-1)  # (B, S)
        onehot = torch.nn.functional.one_hot(labels, k).to(x.dtype)  # (B, S, k)
        counts = onehot.sum(1)  # (B, k)
        sums = onehot.transpose(1, 2) @ x  # (B, k, h)
        newC = torch.where(counts[..., None] > 0, sums / counts.clamp(min=1)[..., None], C)
        settled = ((newC - C).abs() <= 1e-8 + 1e-5 * C.abs()).all(-1).all(-1)  # torch.allclose, per row
        C = torch.where(moving[:, None, None], newC, C)
        moving &= ~settled
        if not moving.any():
            break
    labels = torch.cdist(x, C).argmin(-1)
    weights = torch.nn.functional.one_hot(labels, k).to(x.dtype).mean(1)
    return Clusters(C, weights, labels)
