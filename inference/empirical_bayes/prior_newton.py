"""Gauss-Newton stages for the empirical-Bayes fit: each unit's next proposal from a Laplace
approximation of its posterior, by finite differences through the prediction.

The adapted stages of ``prior_proposals`` move each unit's Gaussian to the weighted moments of
its candidates so far. Where the posterior is far narrower than the proposal (the 4-player
scenario: six hidden goals, each pinned to 0.01-0.03 by an episode's windows), those moments sit
on one or two candidates, and the stages narrow by ``adapt_shrink`` at most, so 40 candidates
per episode never reach the likelihood's peak (the docs' research log, "Why the 4-player centres stay
off"). A Gauss-Newton step uses the residuals instead of the scalar likelihood:

- at each unit's best candidate so far ``z0`` (the largest ``log pi(z) + log p(y | z)``), the
  residuals of its windows ``e(z)`` (``refinement.residuals``) at ``z0`` and at ``z0 +- d_j e_j``
  for every latent coordinate ``j``: ``2 h + 1`` predictions per window, batched over units
  (the closed-loop prediction has no gradients, so the Jacobian is central differences); or
  forward differences, at ``z0 + d_j e_j`` only: ``h + 1`` predictions, exact for residuals
  linear in ``z`` and off by ``O(d)`` otherwise;
- each window's precision ``c``: ``1 / s^2`` for the Gaussian observation model, and for a robust
  one (``VAEConfig.outlier_share``) its components' precisions weighed by their
  responsibilities at ``z0`` (iteratively reweighted least squares), so that a window the
  prediction misses pulls as little as the likelihood lets it;
- the prior's curvature at ``z0``: the round's start mixture's most responsible component
  (or, without a fit, the box's uniform density in the latent, ``2 log sech z``);
- ``H = J' C J + P``, ``g = J' C e(z0) + grad(-log pi)``, step ``-H^-1 g`` (shortened to at most
  ``trust`` of the unit's previous stds, Mahalanobis), and stds ``sqrt(diag H^-1)`` times
  ``proposal_widen``.

With ``EmpiricalPriorConfig.newton_iterations = k > 1`` an adaptation takes ``k`` such steps,
each scored at the point it differentiates at and kept only where it improves the unit's best
point (otherwise halved back toward it): a damped Gauss-Newton search whose points only place
the proposal, like the pilot's candidates, and stay out of EM.

The next stage's candidates are drawn from that Gaussian (``proposal_share`` of them, the rest
from the base proposal), and the densities are the stages' mixture as before, so every
candidate's importance weight stays exact: the step only decides where candidates go. A wrong
step (a kink in the prediction, a failed rollout) costs effective samples, not correctness.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import torch

from ..latent_prior import shared_mixture_log_density
from ..observation_model import robust_log_components
from ..refinement import residuals
from .prior_proposals import box_uniform_log_density

Tensor = torch.Tensor
#: the finite-difference step per coordinate: this times the unit's previous std, within ``FD_RANGE``
FD_FRACTION = 0.2
FD_RANGE = (1e-4, 0.1)
#: the finite differences of the Jacobian: ``central`` (``2 h + 1`` points) or ``forward`` (``h + 1``)
DIFFERENCES = ("central", "forward")


def difference_points(z0: Tensor, step: Tensor, differences: str = "central") -> Tensor:
    """``(n, 2h + 1, h)``: each unit's ``z0 (n, h)``, then ``z0 + step_j e_j`` for every ``j``,
    then ``z0 - step_j e_j`` (``step (n, h)``); ``(n, h + 1, h)`` without the last block for
    ``differences = "forward"``."""
    if differences not in DIFFERENCES:
        raise ValueError(f"differences must be one of {DIFFERENCES}, got {differences!r}")
    d = torch.diag_embed(step)  # (n, h, h): row j is step_j e_j
    sides = [z0[:, None], z0[:, None] + d] + ([z0[:, None] - d] if differences == "central" else [])
    return torch.cat(sides, 1)


def window_precisions(err: Tensor, likelihood_variance: float, outlier_share: float = 0.0,
                      outlier_variance: float = 1.0) -> Tensor:
    """Each window's precision ``(...)`` in the Gauss-Newton objective from its residuals ``err
    (..., W, F)``: ``1 / s^2``, or with an outlier share the responsibility-weighted precisions of
    the robust model's two components (``StructuredVAE.negative_log_likelihood``)."""
    if not outlier_share:
        return torch.full(err.shape[:-2], 1.0 / likelihood_variance, dtype=err.dtype)
    narrow, broad = robust_log_components(err, likelihood_variance, outlier_share, outlier_variance)
    rho = torch.sigmoid(narrow - broad)
    return rho / likelihood_variance + (1 - rho) / outlier_variance


def prior_curvature(z0: Tensor, fit) -> tuple[Tensor, Tensor]:
    """The gradient and diagonal Hessian ``(n, h)`` of ``-log pi`` at ``z0 (n, h)``: the mixture
    ``fit``'s most responsible component's Gaussian, or without a fit the box's uniform density
    in the latent (``-log pi = -2 log sech z + const``: gradient ``2 tanh z``, Hessian ``2 sech^2 z``)."""
    if fit is None:
        t = torch.tanh(z0)
        return 2 * t, 2 * (1 - t**2)
    lw, m, sd = (torch.as_tensor(a, dtype=z0.dtype) for a in fit)
    log_comp = lw - (torch.log(sd) + 0.5 * ((z0[:, None] - m) / sd) ** 2).sum(-1)  # (n, K)
    k = log_comp.argmax(-1)
    return (z0 - m[k]) / sd[k] ** 2, sd[k] ** -2


def gauss_newton_moments(z0: Tensor, err: Tensor, ok: Tensor, step: Tensor, fit, previous_std: Tensor,
                         precisions: Callable[[Tensor], Tensor], widen: float, std_floor: float,
                         trust: float = 3.0) -> tuple[Tensor, Tensor]:
    """Each unit's Gaussian ``(mean, std)`` ``(n, h)`` after one Gauss-Newton step (module
    docstring) from ``z0 (n, h)``, given the residuals ``err (n, 2h + 1, P, W, F)`` of its ``P``
    windows at ``difference_points(z0, step)`` (``(n, h + 1, ...)``: forward differences),
    whether each is a prediction ``ok (n, 2h + 1)`` (or ``(n, h + 1)``),
    and ``precisions`` (``err (..., W, F) -> (...)``, e.g. ``window_precisions``). A coordinate
    whose two differences failed gets no column (the prior's curvature alone); one failed side
    gives a one-sided difference. A unit whose ``z0`` is no prediction keeps ``z0`` and
    ``previous_std``."""
    n, h = z0.shape
    if err.shape[1] == h + 1:  # forward differences: as central ones whose minus side failed
        err = torch.cat([err, torch.full_like(err[:, 1:], math.nan)], 1)
        ok = torch.cat([ok, torch.zeros_like(ok[:, 1:])], 1)
    if err.shape[1] != 2 * h + 1 or ok.shape != err.shape[:2]:
        raise ValueError(f"err must hold 2h + 1 = {2 * h + 1} or h + 1 = {h + 1} points per unit and ok match it, "
                         f"got err {tuple(err.shape)}, ok {tuple(ok.shape)}")
    e0 = err[:, 0]  # (n, P, W, F)
    c = precisions(torch.nan_to_num(e0, nan=0.0, posinf=0.0, neginf=0.0))  # (n, P), at z0
    e0f = torch.where(ok[:, 0, None, None, None], e0, torch.zeros_like(e0))
    plus, minus = err[:, 1 : h + 1], err[:, h + 1 :]
    ok_p, ok_m = ok[:, 1 : h + 1, None, None, None], ok[:, h + 1 :, None, None, None]
    zero = torch.zeros_like(plus)
    central = (plus - minus) / (2 * step[..., None, None, None])
    forward = (plus - e0f[:, None]) / step[..., None, None, None]
    backward = (e0f[:, None] - minus) / step[..., None, None, None]
    J = torch.where(ok_p & ok_m, central, torch.where(ok_p, forward, torch.where(ok_m, backward, zero)))
    J = torch.nan_to_num(J, nan=0.0, posinf=0.0, neginf=0.0)  # (n, h, P, W, F): d e / d z_j
    sqrt_c = c.sqrt()[:, None, :, None, None]
    Jw = (J * sqrt_c).flatten(2)  # (n, h, R)
    ew = (e0f * c.sqrt()[..., None, None]).flatten(1)  # (n, R)
    grad_p, hess_p = prior_curvature(z0, fit)
    H = Jw @ Jw.transpose(1, 2) + torch.diag_embed(hess_p)
    g = (Jw @ ew[..., None])[..., 0] + grad_p
    delta = -torch.linalg.solve(H, g)
    size = (delta / previous_std).norm(dim=-1, keepdim=True)
    delta = delta * torch.clamp(trust / size.clamp(min=1e-300), max=1.0)
    cov = torch.linalg.inv(H)
    std = (widen * torch.diagonal(cov, dim1=-2, dim2=-1).clamp(min=0).sqrt()).clamp(min=std_floor)
    good = ok[:, 0] & torch.isfinite(delta).all(-1) & torch.isfinite(std).all(-1)
    return torch.where(good[:, None], z0 + delta, z0), torch.where(good[:, None], std, previous_std)


def newton_adapter(unit_residuals: Callable[[Tensor], tuple[Tensor, Tensor]], fit,
                   precisions: Callable[[Tensor], Tensor], log_likelihood: Callable[[Tensor], Tensor],
                   widen: float, std_floor: float, iterations: int = 1, trust: float = 3.0,
                   differences: str = "central") -> Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]:
    """``(z0 (n, h), previous_std (n, h)) -> (mean, std)``: ``iterations`` Gauss-Newton steps per
    unit (``gauss_newton_moments``), their residuals from ``unit_residuals(z (n, m, h)) -> (err
    (n, m, P, W, F), ok (n, m))`` at ``difference_points`` with steps ``FD_FRACTION`` of the
    current stds (within ``FD_RANGE``), central or forward (``differences``); for
    ``prior_proposals.staged_candidates``' ``newton``.

    Each iteration scores the point it differentiates at, ``log pi(z) + log_likelihood(err (n, P,
    W, F)) -> (n,)``. A point that improves on the unit's best so far becomes its best and the
    start of the next step; one that does not is replaced by the midpoint between it and the
    best (a step halved). The result is the Gaussian of the step from the best point. These
    search points are not candidates: they only place the next stage's proposal, so the
    importance weights stay exact (``iterations x (2 h + 1)`` predictions per window, or
    ``iterations x (h + 1)`` with forward differences)."""
    if not (isinstance(iterations, int) and iterations >= 1):
        raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
    if differences not in DIFFERENCES:
        raise ValueError(f"differences must be one of {DIFFERENCES}, got {differences!r}")

    def log_prior(z: Tensor) -> Tensor:
        return box_uniform_log_density(z) if fit is None else shared_mixture_log_density(z, *fit)

    def adapt(z0: Tensor, previous_std: Tensor) -> tuple[Tensor, Tensor]:
        z, std = z0, previous_std
        best_z, best_mean, best_std = z0, z0, previous_std
        best_score = torch.full(z0.shape[:1], -math.inf, dtype=z0.dtype)
        for _ in range(iterations):
            step = (FD_FRACTION * std).clamp(*FD_RANGE)
            err, ok = unit_residuals(difference_points(z, step, differences))
            ll = log_likelihood(torch.nan_to_num(err[:, 0], nan=0.0, posinf=0.0, neginf=0.0))
            score = torch.where(ok[:, 0] & torch.isfinite(ll), log_prior(z) + ll, torch.full_like(ll, -math.inf))
            mean, s = gauss_newton_moments(z, err, ok, step, fit, std, precisions, widen, std_floor, trust)
            better = score > best_score
            best_score = torch.where(better, score, best_score)
            best_z, best_mean, best_std = (torch.where(better[:, None], a, b) for a, b in
                                           ((z, best_z), (mean, best_mean), (s, best_std)))
            z = torch.where(better[:, None], mean, 0.5 * (best_z + z))
            std = torch.where(better[:, None], s, std)
        return best_mean, best_std

    return adapt


def episode_residuals(model, windows: Tensor, before: Tensor, theta_known: Tensor, per_unit: int,
                      batch: int = 4096) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
    """``unit_residuals`` for ``newton_adapter``: latents ``z (n, m, h)`` of ``n`` units whose
    ``per_unit`` windows are consecutive rows of ``windows (n P, W, F)`` (with their ``before``
    and ``theta_known``) -> each unit's windows' residuals ``(n, m, P, W, F)`` through
    ``model``'s prediction (``refinement.residuals``) and whether all of them are predictions
    ``(n, m)``."""
    P = per_unit

    def unit_residuals(z: Tensor) -> tuple[Tensor, Tensor]:
        n, m = z.shape[:2]
        with torch.no_grad():
            theta_h = model.decode(z.to(model.box_low.dtype)).double()
        err, ok = residuals(model, theta_h.repeat_interleave(P, 0), windows, before, theta_known, batch)
        return err.view(n, P, m, *err.shape[2:]).transpose(1, 2), ok.view(n, P, m).all(1)

    return unit_residuals


def model_newton_adapter(model, unit_residuals: Callable[[Tensor], tuple[Tensor, Tensor]], fit, widen: float,
                         std_floor: float, iterations: int = 1,
                         differences: str = "central") -> Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]:
    """``newton_adapter`` with ``model``'s observation model: its windows' precisions
    (``window_precisions`` of its variance and outlier share) and its log-likelihood summed over
    a unit's windows."""
    c = model.config
    if c.feature_variances:
        raise ValueError("the Newton proposals take the scalar likelihood_variance; this model has feature_variances")
    return newton_adapter(unit_residuals, fit,
                          lambda e: window_precisions(e, c.likelihood_variance, c.outlier_share, c.outlier_variance),
                          lambda e: -model.negative_log_likelihood(e).double().sum(1), widen, std_floor, iterations,
                          differences=differences)
