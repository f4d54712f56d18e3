"""Where the empirical-Bayes fit's EM starts: a mixture from points, from another model's prior, or from a record.

``empirical_prior --init-prior`` takes another model (``mixture_init_from``: its own mixture
where it is one of the same size on the identity decoder, otherwise a mixture fitted to samples
of its prior) or a fit's JSON record (``init_from_record``). Round 0 without one starts from
k-means of the windows' posterior means (``kmeans_start``).
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from ..belief import kmeans
from ..vae import StructuredVAE
from .prior_em import em_fit
from .prior_proposals import latents_inside

Tensor = torch.Tensor


def mixture_of_samples(z: Tensor, k: int, iterations: int = 100, std_floor: float = 1e-3,
                       generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """A ``k``-component diagonal Gaussian mixture fitted by EM (from k-means) to points ``z (n, h)``:
    ``(log weights (k,), means (k, h), stds (k, h))``. Starts a fit from another model's prior
    (its samples mapped into this model's latent space) when that prior is not such a mixture."""
    z = torch.as_tensor(z, dtype=torch.float64)
    if z.ndim != 2 or len(z) < 2 * k:
        raise ValueError(f"z must have shape (n, h) with n >= 2 k = {2 * k}, got {tuple(z.shape)}")
    init = kmeans_start(z, k, std_floor, generator or torch.Generator().manual_seed(0))
    zeros = z.new_zeros(len(z), 1)
    fit, _ = em_fit(z[:, None], zeros, zeros, init, iterations, std_floor)
    return fit


def kmeans_start(points: Tensor, k: int, std_floor: float, generator: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """A mixture to start EM from: k-means of ``points (n, h)``, each cluster's share (at least
    1e-3, renormalized), centre and spread (the points' spread for a cluster of one)."""
    cl = kmeans(points[None], k, generator=generator)
    labels = cl.labels[0]
    spread = torch.stack([points[labels == j].std(0) if (labels == j).sum() > 1 else points.std(0) for j in range(k)])
    w = cl.weights[0].clamp(min=1e-3)
    return torch.log(w / w.sum()), cl.centers[0], spread.clamp(min=std_floor)


def mixture_init_from(source: StructuredVAE, model: StructuredVAE, k: int, samples: int = 20000,
                      generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """A start for ``model``'s ``k``-component mixture prior from ``source``'s prior (same
    scenario): ``source``'s own mixture if it is one of ``k`` components on the identity decoder
    (continuing a fit), otherwise ``mixture_of_samples`` of ``samples`` of its prior mapped into
    ``model``'s latent space (``latent_of``; samples on the box's faces moved inside by 1e-4 of
    its width)."""
    if source.scenario.name != model.scenario.name or source.scenario.hidden_dim != model.scenario.hidden_dim:
        raise ValueError(f"source prior of scenario {source.scenario.name!r}, model of {model.scenario.name!r}")
    c = source.config
    if (c.decoder, c.latent_prior, c.prior_components) == ("identity", "mixture", k):
        return source.prior_log_weights.double(), source.prior_means.double(), source.prior_stds.double()
    from ..belief import Belief

    g = generator or torch.Generator().manual_seed(0)
    with torch.no_grad():
        z = latents_inside(model, Belief(source).prior_samples(samples, g).double())
    return mixture_of_samples(z, k, generator=g)


def init_from_record(path: str | Path, k: int, h: int) -> tuple[Tensor, Tensor, Tensor]:
    """A start for a ``k``-component mixture prior on an ``h``-D latent from a fit's record (the
    ``.fit.json`` beside a fitted model, or any JSON object with a ``"prior"`` of ``weights``,
    ``means`` and ``stds``): its mixture (log weights, means, stds; float64)."""
    try:
        prior = json.loads(Path(path).read_text())["prior"]
        fit = (torch.as_tensor(prior["weights"], dtype=torch.float64).log(), torch.as_tensor(prior["means"], dtype=torch.float64),
               torch.as_tensor(prior["stds"], dtype=torch.float64))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a fit record with a prior of weights, means and stds ({e!r})") from None
    if fit[0].shape != (k,) or fit[1].shape != (k, h) or fit[2].shape != (k, h):
        raise ValueError(f"{path}: a prior of shapes {[tuple(t.shape) for t in fit]}, expected ({k},), ({k}, {h}), ({k}, {h})")
    w = fit[0].exp()
    if not (torch.isfinite(fit[1]).all() and torch.isfinite(fit[2]).all() and (fit[2] > 0).all()
            and torch.isfinite(fit[0]).all() and abs(float(w.sum()) - 1) < 1e-6):
        raise ValueError(f"{path}: a prior needs positive weights summing to 1 (sum {float(w.sum())}), finite means and "
                         f"positive finite stds")
    return fit[0] - torch.logsumexp(fit[0], 0), fit[1], fit[2]


