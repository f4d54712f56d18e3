"""Distances and calibration of posterior samples: the measures of the inference report.

All work on batches of windows: samples ``(B, S, h)`` of the hidden parameters, optionally
importance weights ``(B, S)`` (rows summing to 1).

- ``kde_nll``: the truth's negative log-likelihood under a Gaussian kernel density (Scott's
  bandwidth) of the samples;
- ``hdr_rank`` / ``coverage``: the share of samples denser than the truth, so that the truth
  lies in the ``a``-highest-density region iff that share is below ``a``; coverage per level;
- ``energy_distance``: between two weighted samples, plain (V-statistic) or unbiased;
- ``mode_mass``: the posterior's mass on each of a scenario's modes.
"""
from __future__ import annotations

import math

import numpy as np
import torch


def kde_nll(samples: torch.Tensor, truth: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """``-log p(truth)`` under a Gaussian KDE of ``samples (B, S, h)`` (Scott's rule), ``(B,)``;
    ``weights (B, S)``: importance weights (rows summing to 1; the bandwidth then uses the
    weighted spread and the effective sample size)."""
    B, S, h = samples.shape
    bw, logw = _bandwidth(samples, weights)
    z = (truth[:, None] - samples) / bw[:, None]
    logk = -0.5 * (z**2).sum(-1) - torch.log(bw).sum(-1, keepdim=True) - 0.5 * h * math.log(2 * math.pi)
    return -torch.logsumexp(logw + logk, -1)


def _bandwidth(samples: torch.Tensor, weights: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Scott's bandwidth ``(B, h)`` and the log weights ``(B, S)`` of (weighted) samples."""
    B, S, h = samples.shape
    if weights is None:
        return samples.std(1).clamp(min=1e-4) * S ** (-1.0 / (h + 4)), samples.new_full((B, S), -math.log(S))
    w = weights.to(samples.dtype)
    mean = (w[..., None] * samples).sum(1, keepdim=True)
    std = ((w[..., None] * (samples - mean) ** 2).sum(1)).sqrt().clamp(min=1e-4)
    n_eff = 1.0 / (w**2).sum(-1, keepdim=True)
    return std * n_eff ** (-1.0 / (h + 4)), torch.log(w)


def hdr_rank(samples: torch.Tensor, truth: torch.Tensor, chunk: int = 8, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Share of the samples ``(B, S, h)`` whose kernel density (Scott's bandwidth, as
    ``kde_nll``; leave-one-out at the samples) exceeds that of ``truth (B, h)``: ``(B,)``. The
    truth lies in the ``a``-highest-density region of the posterior iff its rank is below
    ``a``, so for a calibrated posterior the ranks are uniform on [0, 1]. ``weights (B, S)``:
    importance weights (the density is the weighted one, the share is the weighted share)."""
    B, S, h = samples.shape
    bw, logw = _bandwidth(samples, weights)
    share = logw.exp()
    out = torch.empty(B, dtype=samples.dtype)
    for lo in range(0, B, chunk):  # (chunk, S, S, h) at a time
        x, w, lw = samples[lo : lo + chunk], bw[lo : lo + chunk, None], logw[lo : lo + chunk]  # (c, S, h), (c, 1, h), (c, S)
        zt = (truth[lo : lo + chunk, None] - x) / w
        at_truth = torch.logsumexp(lw - 0.5 * (zt**2).sum(-1), -1)
        logk = lw[:, None, :] - 0.5 * (((x[:, :, None] - x[:, None]) / w[:, None]) ** 2).sum(-1)
        logk.diagonal(dim1=1, dim2=2).fill_(-math.inf)  # a sample's own kernel would raise its density
        # leave-one-out: renormalize by the other samples' total weight
        at_samples = torch.logsumexp(logk, -1) - torch.log1p(-share[lo : lo + chunk].clamp(max=1 - 1e-12))
        above = (at_samples > at_truth[:, None]).to(samples.dtype)
        out[lo : lo + chunk] = above.mean(-1) if weights is None else (share[lo : lo + chunk] * above).sum(-1)
    return out


CALIBRATION_LEVELS = tuple(np.round(np.arange(0.05, 1.0, 0.05), 2))  #: levels of the reliability curve


def coverage(ranks: torch.Tensor, mask: np.ndarray, levels=CALIBRATION_LEVELS) -> dict[str, float] | None:
    """Coverage of the truth by the ``a``-highest-density regions, per level (percent)."""
    m = torch.as_tensor(mask)
    if not m.any():
        return None
    r = ranks[m]
    return {f"{a:.2f}": float(100 * (r < a).double().mean()) for a in levels}


def coverage_standard_error(ranks: torch.Tensor, mask: np.ndarray, episodes: np.ndarray, level: float) -> float:
    """Standard error (percentage points) of ``coverage``'s figure at ``level`` over the windows
    in ``mask``, with the windows of one episode ``episodes (B,)`` as one cluster: the windows of
    an episode share its truth and overlap, so they are not independent draws, and the
    binomial error of the window count understates the spread (cluster-robust, with the
    ``G / (G - 1)`` correction of ``G`` episodes; ``nan`` for one episode)."""
    m = np.asarray(mask, dtype=bool)
    hit = (ranks[torch.as_tensor(m)] < level).double().numpy()
    ep = np.asarray(episodes)[m]
    _, cluster = np.unique(ep, return_inverse=True)
    groups = cluster.max() + 1 if len(cluster) else 0
    if groups < 2:
        return float("nan")
    resid = np.bincount(cluster, weights=hit - hit.mean(), minlength=groups)
    return float(100 * np.sqrt(groups / (groups - 1) * (resid**2).sum()) / len(hit))


def energy_distance(x: torch.Tensor, wx: torch.Tensor, y: torch.Tensor, wy: torch.Tensor | None = None,
                    unbiased: bool = False) -> torch.Tensor:
    """Energy distance between weighted samples ``x (B, S, h)`` (weights ``wx (B, S)``, rows
    summing to 1) and ``y (B, R, h)`` (weights ``wy (B, R)``, default equal), per row ``(B,)``.

    The plain estimate (the V-statistic, ``unbiased=False``: the report's figure) counts every
    sample's zero distance to itself in ``E|X - X'|`` and ``E|Y - Y'|``, so two finite samples
    of one distribution score above 0, the more the fewer their effective samples. With
    ``unbiased=True`` those within-sample terms are the U-statistic's,
    ``sum_{i != j} w_i w_j d_ij / (1 - sum_i w_i^2)``, an (up to self-normalization) unbiased
    estimate of the squared distance, clamped at 0 before the square root."""
    if wy is None:
        wy = torch.full(y.shape[:2], 1.0 / y.shape[1], dtype=x.dtype)
    y, wy = y.to(x.dtype), wy.to(x.dtype)
    xy = (wx[:, :, None] * wy[:, None, :] * torch.cdist(x, y)).sum((1, 2))
    xx = (wx[:, :, None] * wx[:, None, :] * torch.cdist(x, x)).sum((1, 2))
    yy = (wy[:, :, None] * wy[:, None, :] * torch.cdist(y, y)).sum((1, 2))
    if unbiased:  # sum_{i != j} w_i w_j = (sum w)^2 - sum w^2
        xx = xx / (wx.sum(-1) ** 2 - (wx**2).sum(-1)).clamp(min=1e-12)
        yy = yy / (wy.sum(-1) ** 2 - (wy**2).sum(-1)).clamp(min=1e-12)
    return (2 * xy - xx - yy).clamp(min=0).sqrt()


def mode_mass(scenario, samples: torch.Tensor, theta, weights: torch.Tensor | None = None) -> np.ndarray:
    """Posterior mass on each mode ``(B, modes)`` of samples ``(B, S, h)`` of the hidden
    parameters (``weights (B, S)``: importance weights; default equal), labelled by
    ``scenario.mode_of`` with the windows' known parameters ``theta (B, p)``."""
    B, S, _ = samples.shape
    th = torch.as_tensor(np.asarray(theta), dtype=torch.float64)
    full = scenario.with_hidden(th[:, None].expand(B, S, -1), samples.to(torch.float64))
    modes = scenario.mode_of(full.reshape(B * S, -1).numpy()).reshape(B, S)
    w = np.full((B, S), 1.0 / S) if weights is None else np.asarray(weights, dtype=float)
    return np.stack([(w * (modes == k)).sum(-1) for k in range(len(scenario.mode_names))], -1)
