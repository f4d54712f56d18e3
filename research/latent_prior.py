"""Experiment (issue: inference quality): an empirical-Bayes latent prior for a trained VAE.

The VAE is trained with the latent prior ``N(0, I)``; its decoder pushes that prior onto the
box of hidden parameters, and nothing in the ELBO makes the pushforward's mode weights match
the data's (the bounded intersection model puts 0.37 of its prior on *left*, the training data
0.45, the truth 0.50; ``docs/research-log/``). This script refits the latent prior after training,
with the encoder and decoder held fixed, as a diagonal Gaussian mixture

    pi(z) = sum_k w_k N(z; m_k, diag(s_k^2)),

by maximizing the marginal likelihood of the training windows, with no game solved:
``q(z | y)`` was trained toward ``p(y | z) N(z; 0, I) / p(y)``, so ``q(z | y) / N(z; 0, I)`` is
the likelihood of ``y`` up to a constant, and

    log p_pi(y_n) ~ log mean_j pi(z_nj) / N(z_nj; 0, I),      z_nj ~ q(z | y_n), j = 1 .. S.

EM over the pair (draw ``j``, component ``k``) with the draws held fixed: responsibilities
``g_njk ~ w_k N(z_nj; m_k, s_k) / N(z_nj; 0, I)`` normalized over ``(j, k)`` per window, then
``w_k = mean_n sum_j g_njk`` and ``m_k, s_k^2`` the ``g``-weighted mean and variance of the
draws (``s_k`` floored at ``--std-floor``). The posterior under ``pi`` is ``q(z | y) pi(z) /
N(z; 0, I)``: ``oversample * n`` draws of ``q``, weighed by ``pi / N(0, I)``, ``n`` resampled.

It then measures, on held-out windows, the decoded prior (mode weights and means) and both
posteriors (plain ``q`` and reweighted) against the report's importance-sampling reference
(energy distance, posterior-mean error, HDR coverage, mass on each mode). Result (2026-12-16,
``docs/research-log/``): the held-out marginal likelihood rises, the prior's left weight moves from
0.37 to 0.40-0.43, but the mixture concentrates on two points of the decoder's curve, the mode
means move away from the truth and the posterior's distance to the reference grows; not
adopted.

    python research/latent_prior.py --model inference/checkpoints/intersection_bounded.pt \
        --dataset data/intersection.npz [--components 2] [--std-floor 0.7] [--is-windows 60]
"""
from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.belief import kmeans, q_latents
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.quality.posterior_metrics import energy_distance, hdr_rank, mode_mass
from bayes_inverse.inference.quality.report import importance_posterior, prior_summary
from bayes_inverse.inference.vae import StructuredVAE

from bayes_inverse import seeding

Tensor = torch.Tensor


def _log_normal(z: Tensor) -> Tensor:
    """``log N(z; 0, I)`` over the last axis."""
    return (-0.5 * z**2 - 0.5 * math.log(2 * math.pi)).sum(-1)


@dataclass
class LatentMixture:
    """A diagonal Gaussian mixture over the latent space (float64 tensors)."""

    log_weights: Tensor  #: (K,) log mixture weights (logsumexp 0)
    mean: Tensor  #: (K, L)
    std: Tensor  #: (K, L), positive

    def __post_init__(self):
        lw, m, s = self.log_weights, self.mean, self.std
        if lw.ndim != 1 or m.ndim != 2 or m.shape != s.shape or m.shape[0] != lw.shape[0]:
            raise ValueError(f"a latent mixture needs log_weights (K,), mean and std (K, L); got "
                             f"{tuple(lw.shape)}, {tuple(m.shape)}, {tuple(s.shape)}")
        if not (torch.isfinite(m).all() and torch.isfinite(s).all() and (s > 0).all()):
            raise ValueError("latent mixture means must be finite and standard deviations positive")
        if not torch.isfinite(lw).any() or abs(float(torch.logsumexp(lw, 0))) > 1e-6:
            raise ValueError(f"latent mixture weights must sum to 1, got {float(lw.exp().sum())}")

    @property
    def latent_dim(self) -> int:
        return self.mean.shape[1]

    @staticmethod
    def standard(latent_dim: int) -> LatentMixture:
        """``N(0, I)``, the VAE's training prior, as a one-component mixture."""
        z = torch.zeros(1, latent_dim, dtype=torch.float64)
        return LatentMixture(torch.zeros(1, dtype=torch.float64), z, torch.ones_like(z))

    def component_log_prob(self, z: Tensor) -> Tensor:
        """``log N(z; m_k, s_k)`` of every component at ``z (..., L)``: ``(..., K)``."""
        d = (z.to(self.mean.dtype)[..., None, :] - self.mean) / self.std  # (..., K, L)
        return (-0.5 * d**2 - torch.log(self.std) - 0.5 * math.log(2 * math.pi)).sum(-1)

    def log_prob(self, z: Tensor) -> Tensor:
        """``log pi(z)`` at ``z (..., L)``: ``(...)``."""
        return torch.logsumexp(self.log_weights + self.component_log_prob(z), -1)

    def sample(self, generator, batch: int | None, n: int) -> Tensor:
        """``(n, L)`` draws (``batch=None``; ``generator``: a ``torch.Generator`` or ``None``) or
        ``(batch, n, L)`` (``generator`` may be ``EpisodeStreams``, one stream per row)."""
        rows = 1 if batch is None else batch
        u = seeding.rand(generator, rows, n, dtype=torch.float64)
        eps = seeding.randn(generator, rows, n, self.latent_dim, dtype=torch.float64)
        cdf = self.log_weights.exp().cumsum(0)[:-1]
        comp = (u[..., None] > cdf).sum(-1)  # (rows, n) in [0, K)
        z = self.mean[comp] + self.std[comp] * eps
        return z[0] if batch is None else z


@dataclass
class FitResult:
    prior: LatentMixture
    #: per iteration: the sampled log marginal likelihood per window, training and held-out
    #: (relative to the VAE's own prior N(0, I), whose value is 0 on both)
    history: list[dict] = field(default_factory=list)
    settings: dict = field(default_factory=dict)


@torch.no_grad()
def fit_latent_prior(model: StructuredVAE, windows: Tensor, components: int = 4, draws: int = 32, iterations: int = 50,
                     std_floor: float = 0.05, held_out: Tensor | None = None, seed: int = 0,
                     chunk: int = 2048) -> FitResult:
    """Fit the empirical-Bayes latent prior (module docstring) to windows ``(N, W, F)``.

    Args:
        components: mixture components ``K``.
        draws: draws of ``q(z | y)`` per window ``S``.
        iterations: EM iterations.
        std_floor: lower bound on every component's standard deviation (latent units).
        held_out: windows on which the objective is also recorded (not fitted).
        seed: seeds the draws and the initial components.
        chunk: windows per step of the EM's accumulation (bounds the memory).
    """
    if not isinstance(components, int) or components < 1:
        raise ValueError(f"components must be an integer >= 1, got {components!r}")
    if not isinstance(draws, int) or draws < 1:
        raise ValueError(f"draws must be an integer >= 1, got {draws!r}")
    if not std_floor > 0:
        raise ValueError(f"std_floor must be > 0, got {std_floor!r}")
    g = torch.Generator().manual_seed(seed)
    z = q_latents(model, windows, draws, g)[0].double()  # (N, S, L)
    N, S, L = z.shape
    base = _log_normal(z)  # (N, S)
    zh = None if held_out is None or len(held_out) == 0 else q_latents(model, held_out, draws, g)[0].double()
    # initial components: k-means (``belief.kmeans``) of the windows' posterior means, unit spread
    centres = kmeans(z.mean(1)[None], components, generator=g).centers[0]
    prior = LatentMixture(torch.full((components,), -math.log(components), dtype=torch.float64), centres,
                          torch.ones(components, L, dtype=torch.float64))

    def objective(zz, bb, p):
        return float(sum((torch.logsumexp(p.log_prob(zz[lo : lo + chunk]) - bb[lo : lo + chunk], -1)
                          - math.log(zz.shape[1])).sum() for lo in range(0, zz.shape[0], chunk)) / zz.shape[0])

    history = []
    for it in range(iterations):
        # E and M steps accumulated over chunks of windows: (chunk, S, K, L) at a time
        total, mass = 0.0, z.new_zeros(components)
        gz, gzz = z.new_zeros(components, L), z.new_zeros(components, L)
        for lo in range(0, N, chunk):
            zc, bc = z[lo : lo + chunk], base[lo : lo + chunk]
            logr = (prior.log_weights + prior.component_log_prob(zc) - bc[..., None]).flatten(1)  # (c, S K)
            total += float((torch.logsumexp(logr, -1) - math.log(S)).sum())
            gamma = torch.softmax(logr, -1).view(zc.shape[0], S, components)
            mass += gamma.sum((0, 1))
            gz += torch.einsum("nsk,nsl->kl", gamma, zc)
            gzz += torch.einsum("nsk,nsl->kl", gamma, zc**2)
        rec = {"iteration": it, "train": total / N}
        if zh is not None:
            rec["held_out"] = objective(zh, _log_normal(zh), prior)
        history.append(rec)
        keep = mass > 1e-12
        mean = torch.where(keep[:, None], gz / mass.clamp(min=1e-300)[:, None], prior.mean)
        var = torch.where(keep[:, None], gzz / mass.clamp(min=1e-300)[:, None] - mean**2, prior.std**2)
        log_weights = torch.log((mass / N).clamp(min=1e-300))
        prior = LatentMixture(log_weights - torch.logsumexp(log_weights, 0), mean, var.clamp(min=std_floor**2).sqrt())
    final = {"iteration": iterations, "train": objective(z, base, prior)}
    if zh is not None:
        final["held_out"] = objective(zh, _log_normal(zh), prior)
    history.append(final)
    settings = {"components": components, "draws": draws, "iterations": iterations, "std_floor": std_floor,
                "windows": N, "held_out_windows": 0 if zh is None else zh.shape[0], "seed": seed}
    return FitResult(prior, history, settings)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--components", type=int, default=2)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--std-floor", type=float, default=0.05)
    ap.add_argument("--is-windows", type=int, default=60, help="held-out windows with an importance-sampling reference")
    ap.add_argument("--is-samples", type=int, default=500)
    ap.add_argument("--samples", type=int, default=500, help="posterior samples per window")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.set_grad_enabled(False)
    model = load_model(args.model)
    sc = model.scenario
    train_set, val = WindowDataset.load(args.dataset).split()
    t0 = time.perf_counter()
    fit = fit_latent_prior(model, torch.as_tensor(train_set.windows), args.components, iterations=args.iterations,
                           std_floor=args.std_floor, held_out=torch.as_tensor(val.windows), seed=args.seed)
    out = {"settings": fit.settings, "fit_seconds": time.perf_counter() - t0, "history": [fit.history[0], fit.history[-1]],
           "weights": fit.prior.log_weights.exp().tolist()}

    class _Prior:  # the two priors, as ``report.prior_summary`` samples them
        def __init__(self, p):
            self.p = p

        def prior_samples(self, n, g):
            return model.decode(self.p.sample(g, None, n).float())

    out["prior"] = {name: prior_summary(_Prior(p), sc, seed=args.seed)
                    for name, p in (("standard", LatentMixture.standard(model.config.latent_dim)), ("fitted", fit.prior))}
    rng = np.random.default_rng(args.seed)
    idx = np.sort(rng.choice(len(val), min(500, len(val)), replace=False))
    sub = val.subset(idx)  # the report's held-out windows (same seed, same draw)
    j = np.sort(rng.choice(len(idx), min(args.is_windows, len(idx)), replace=False))
    ref_s, ref_w = importance_posterior(model, sub, j, args.is_samples, rng)
    truth = torch.as_tensor(sc.hidden(sub.theta[j]))
    w = torch.as_tensor(sub.windows[j], dtype=torch.float32)
    g = torch.Generator().manual_seed(args.seed)
    early = torch.as_tensor(sub.start[j] < 15)
    n = args.samples
    zq = q_latents(model, w, 4 * n, g)[0]  # the fitted prior's posterior as weighted draws (no duplicates from resampling)
    wq = torch.softmax(fit.prior.log_prob(zq) - _log_normal(zq.double()), -1)
    rows = {"reference": (ref_s, ref_w),
            "q (standard prior)": (model.decode(zq[:, :n]).double(), torch.full((len(j), n), 1.0 / n, dtype=torch.float64)),
            "reweighted (fitted prior)": (model.decode(zq).double(), wq)}
    out["posteriors"] = {}
    for name, (smp, wt) in rows.items():
        ed = energy_distance(ref_s, ref_w, smp, wt)
        ranks = hdr_rank(smp, truth, weights=wt)
        out["posteriors"][name] = {
            "energy_distance": float(ed.mean()), "energy_distance_early": float(ed[early].mean()),
            "energy_distance_later": float(ed[~early].mean()),
            "mean_error": float((((wt[..., None] * smp).sum(1)) - truth).norm(dim=-1).mean()),
            "coverage_50": float(100 * (ranks < 0.5).double().mean()), "coverage_90": float(100 * (ranks < 0.9).double().mean()),
            "median_ess": float((1.0 / (wt**2).sum(-1)).median()),
            "mass": mode_mass(sc, smp, sub.theta[j], wt).mean(0).tolist()}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
