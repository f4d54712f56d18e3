"""Gauss-Newton stages of the empirical-Bayes fit (``inference/prior_newton.py``): the step and
the Laplace stds against closed forms, the robust weights, exact importance weights when the
stages follow the steps, and a fit on highway windows."""
import dataclasses
import math

import pytest
import torch
from bayes_inverse.inference.empirical_bayes.empirical_prior import EmpiricalPriorConfig, fit_empirical_prior
from bayes_inverse.inference.empirical_bayes.prior_newton import (
    difference_points,
    gauss_newton_moments,
    newton_adapter,
    prior_curvature,
    window_precisions,
)
from bayes_inverse.inference.empirical_bayes.prior_proposals import (
    box_uniform_log_density,
    mixture_log_density_of_stages,
    staged_candidates,
)


def linear_problem(n=5, h=3, P=2, W=4, F=2, seed=0):
    """Per unit, residuals ``e(z) = A z - b`` over ``P`` windows of ``W x F`` features."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, P, W, F, h, generator=g, dtype=torch.float64)
    b = torch.randn(n, P, W, F, generator=g, dtype=torch.float64)

    def unit_residuals(z):  # (n, m, h) -> (n, m, P, W, F), ok
        err = torch.einsum("npwfh,nmh->nmpwf", A, z) - b[:, None]
        return err, torch.ones(z.shape[:2], dtype=torch.bool)

    return A, b, unit_residuals


@pytest.mark.parametrize("differences", ["central", "forward"])
def test_one_step_is_the_laplace_approximation_of_a_linear_gaussian_posterior(differences):
    """Linear residuals, a Gaussian observation model and a one-component prior: one step from
    anywhere lands on the exact posterior mean, and the stds are the posterior's times
    ``widen`` (central or forward differences: both exact here, the forward ones at ``h + 1``
    points per unit); the prior's curvature is its Gaussian's (or the box density's)."""
    n, h, s2, widen = 5, 3, 0.3, 1.5
    A, b, residuals_of = linear_problem(n, h)
    points = []

    def unit_residuals(z):
        points.append(z.shape[1])
        return residuals_of(z)

    fit = (torch.zeros(1, dtype=torch.float64), torch.full((1, h), 0.4, dtype=torch.float64),
           torch.full((1, h), 0.7, dtype=torch.float64))
    gauss = lambda e: -(e**2).sum((-1, -2, -3)) / (2 * s2)  # noqa: E731
    adapt = newton_adapter(unit_residuals, fit, lambda e: window_precisions(e, s2), gauss, widen, 1e-6, trust=1e9,
                           differences=differences)
    z0 = torch.randn(n, h, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    mean, std = adapt(z0, torch.ones(n, h, dtype=torch.float64))
    assert points == [2 * h + 1 if differences == "central" else h + 1]
    Af = A.flatten(1, 3)  # (n, R, h)
    prec = Af.transpose(1, 2) @ Af / s2 + torch.eye(h, dtype=torch.float64) / 0.49
    rhs = (Af.transpose(1, 2) @ b.flatten(1)[..., None])[..., 0] / s2 + 0.4 / 0.49
    torch.testing.assert_close(mean, torch.linalg.solve(prec, rhs), rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(std, widen * torch.diagonal(torch.linalg.inv(prec), dim1=-2, dim2=-1).sqrt())
    z = torch.tensor([[0.3, -1.2]], dtype=torch.float64, requires_grad=True)
    (-box_uniform_log_density(z)).sum().backward()
    grad, hess = prior_curvature(z.detach(), None)
    torch.testing.assert_close(grad, z.grad)
    torch.testing.assert_close(hess, 2 / torch.cosh(z.detach()) ** 2)
    with pytest.raises(ValueError, match="differences must be one of"):
        newton_adapter(unit_residuals, fit, lambda e: window_precisions(e, s2), gauss, widen, 1e-6, differences="backward")
    with pytest.raises(ValueError, match="err must hold"):
        err, ok = residuals_of(difference_points(z0, torch.full((n, h), 0.1, dtype=torch.float64)))
        gauss_newton_moments(z0, err[:, :h], ok[:, :h], torch.ones(n, h, dtype=torch.float64), fit,
                             torch.ones(n, h, dtype=torch.float64), lambda e: window_precisions(e, s2), 1.0, 1e-6)


def test_a_step_is_cut_to_the_trust_region_and_failures_degrade_gracefully():
    """The step is at most ``trust`` previous stds long (Mahalanobis); a coordinate whose
    differences both failed gets the prior's curvature alone; a unit whose start is no
    prediction keeps its start and its previous stds."""
    n, h = 4, 3
    A, b, unit_residuals = linear_problem(n, h, seed=2)
    prev = torch.full((n, h), 0.01, dtype=torch.float64)
    z0 = torch.zeros(n, h, dtype=torch.float64)
    step = torch.full((n, h), 1e-3, dtype=torch.float64)
    err, ok = unit_residuals(difference_points(z0, step))
    prec = lambda e: window_precisions(e, 0.1)  # noqa: E731
    mean, std = gauss_newton_moments(z0, err, ok, step, None, prev, prec, 1.0, 1e-6, trust=2.0)
    torch.testing.assert_close(((mean - z0) / prev).norm(dim=-1), torch.full((n,), 2.0, dtype=torch.float64))
    ok = ok.clone()
    ok[0, 1] = ok[0, 1 + h] = False  # unit 0, coordinate 0: both sides failed
    ok[1, 0] = False  # unit 1: its start failed
    mean, std = gauss_newton_moments(z0, err, ok, step, None, prev, prec, 1.0, 1e-6, trust=1e9)
    assert torch.isfinite(mean).all() and torch.isfinite(std).all()
    torch.testing.assert_close(mean[1], z0[1])
    torch.testing.assert_close(std[1], prev[1])
    torch.testing.assert_close(std[0, 0], torch.tensor(0.5**0.5, dtype=torch.float64))  # the box's curvature 2 sech^2(0) alone
    assert std[0, 0] > 5 * std[2, 0]


def test_robust_windows_pull_by_their_components_responsibility():
    """With an outlier share, a window fit well has the Gaussian's precision and one far off has
    the broad component's; without, every window has ``1 / s^2``."""
    err = torch.zeros(2, 5, 3, dtype=torch.float64)
    err[1] = 3.0
    c = window_precisions(err, 0.1, 0.05, 1.0)
    torch.testing.assert_close(c, torch.tensor([10.0, 1.0], dtype=torch.float64), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(window_precisions(err, 0.1), torch.full((2,), 10.0, dtype=torch.float64))


@pytest.mark.parametrize("density", ["mixture", "own"])
def test_newton_stages_keep_the_marginal_likelihood_and_raise_the_effective_sample_size(density):
    """A known sharp likelihood (1-D, ``N(z; c, 0.05)`` per unit, the box's uniform prior; the
    residual ``(z - c) / 0.05`` at unit variance): with Gauss-Newton stages the densities are
    still the stages' mixture, the marginal likelihood estimate still averages to the truth
    (the importance weights stay exact whatever the steps), and the effective sample size is
    far above the moment-adapted stages'."""
    n, sizes = 20_000, [8, 8, 8]
    cfg = EmpiricalPriorConfig(candidates=24, adapt_stages=3, stage_density=density)
    c = torch.rand(n, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 1.6 - 0.8

    def residual(z):
        return (z[..., 0] - c[:, None]) / 0.05

    def log_lik(z):
        return -0.5 * residual(z) ** 2 - math.log(0.05 * math.sqrt(2 * math.pi))

    def unit_residuals(z):
        return residual(z)[..., None, None, None], torch.ones(z.shape[:2], dtype=torch.bool)

    newton = newton_adapter(unit_residuals, None, lambda e: window_precisions(e, 1.0), lambda e: -0.5 * (e**2).sum((-1, -2, -3)),
                            cfg.proposal_widen, cfg.std_floor)
    g = torch.Generator().manual_seed(1)
    z, log_r, ll, moments, _ = staged_candidates(n, sizes, 1, cfg, g, None, None, log_lik, newton=newton)
    if density == "mixture":
        torch.testing.assert_close(log_r, mixture_log_density_of_stages(z, cfg, None, moments, sizes))
    logw = box_uniform_log_density(z) + ll - log_r
    t = torch.linspace(-8, 8, 801, dtype=torch.float64)
    prior_at = torch.exp(box_uniform_log_density((c[:, None] + 0.05 * t)[..., None]))
    truth = torch.trapezoid(prior_at * torch.exp(-0.5 * t**2) / math.sqrt(2 * math.pi), t, dim=-1)
    ratio = float(logw.exp().mean(1).mean() / truth.mean())
    assert abs(ratio - 1) < (0.05 if density == "mixture" else 0.02), ratio
    ess = lambda lw: float((torch.softmax(lw, -1) ** 2).sum(-1).reciprocal().median())  # noqa: E731
    z_m, log_r_m, ll_m, _, _ = staged_candidates(n, sizes, 1, cfg, torch.Generator().manual_seed(1), None, None, log_lik)
    assert ess(logw) > 1.5 * ess(box_uniform_log_density(z_m) + ll_m - log_r_m), (ess(logw), ess(box_uniform_log_density(z_m) + ll_m - log_r_m))
    with pytest.raises(ValueError, match="newton or blocks"):
        staged_candidates(2, sizes, 1, cfg, g, None, None, log_lik, blocks=[[0]], newton=newton)


def test_a_fit_adapts_by_gauss_newton_steps(eb_vae, highway_data, same_modes):
    """On highway episodes (sharp posteriors of the desired speed), Gauss-Newton stages through
    the model's own prediction give a larger median effective sample size than moment-adapted
    stages of as many candidates, the record counts the step's predictions (``2 h + 1`` per
    window and later stage), and the two fits land on the same speeds."""
    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=8, candidates=12, rounds=1, iterations=20, episode_windows=3, adapt_stages=3)
    start = (eb_vae.prior_log_weights.clone(), eb_vae.prior_means.clone(), eb_vae.prior_stds.clone())
    moments = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0))
    eb_vae.set_latent_prior(*start)
    newton = fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, adapt_method="gauss_newton"),
                                 torch.Generator().manual_seed(0))
    r_m, r_n = moments["rounds"][0], newton["rounds"][0]
    assert r_m["newton_solves"] == 0 and r_n["newton_solves"] == 8 * 3 * 3 * 2 and r_n["adapt_method"] == "gauss_newton"
    assert r_n["median_effective_sample_size"] > 1.3 * r_m["median_effective_sample_size"], (r_m, r_n)
    same_modes(eb_vae, newton, moments, cfg.windows)
    eb_vae.set_latent_prior(*start)
    forward = fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, adapt_method="gauss_newton", newton_differences="forward"),
                                  torch.Generator().manual_seed(0))
    r_f = forward["rounds"][0]
    assert r_f["newton_solves"] == 8 * 3 * 2 * 2  # h + 1 = 2 predictions per window and later stage
    assert r_f["median_effective_sample_size"] > 1.3 * r_m["median_effective_sample_size"], (r_m, r_f)
    same_modes(eb_vae, forward, moments, cfg.windows)
    with pytest.raises(ValueError, match="adapt_blocks 'joint'"):
        EmpiricalPriorConfig(adapt_method="gauss_newton", adapt_blocks="players")
    with pytest.raises(ValueError, match="adapt_method must be one of"):
        EmpiricalPriorConfig(adapt_method="newton")
    with pytest.raises(ValueError, match="newton_differences must be one of"):
        EmpiricalPriorConfig(newton_differences="backward")


@pytest.mark.parametrize("differences", ["central", "forward"])
def test_iterations_keep_improving_steps_and_halve_the_others(differences):
    """Residuals ``atan(z - c)`` from 3 away (a flat prior, no trust region): a single Gauss-Newton
    step overshoots to about ``c - 9.5``; iterations that keep only improving points and halve
    the rest converge on ``c``, with central or forward differences (whose Jacobian is off by
    ``O(step)``, which moves the stds but not the root)."""
    n = 4
    c = torch.linspace(-1, 1, n, dtype=torch.float64)

    def unit_residuals(z):
        return torch.atan(z[..., 0] - c[:, None])[..., None, None, None], torch.ones(z.shape[:2], dtype=torch.bool)

    flat = (torch.zeros(1, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64), torch.full((1, 1), 1e4, dtype=torch.float64))
    gauss = lambda e: -0.5 * (e**2).sum((-1, -2, -3))  # noqa: E731
    prec = lambda e: window_precisions(e, 1.0)  # noqa: E731
    z0, std = (c + 3)[:, None], torch.ones(n, 1, dtype=torch.float64)
    one, _ = newton_adapter(unit_residuals, flat, prec, gauss, 1.0, 1e-6, iterations=1, trust=1e9,
                            differences=differences)(z0, std)
    assert (one[:, 0] - c < -9).all(), one
    if differences == "central":  # the derivative at 3 to O(step^2): 1 / 10
        torch.testing.assert_close(one[:, 0] - c, torch.full((n,), 3 - 10 * math.atan(3), dtype=torch.float64), atol=0.02, rtol=0)
    many, s = newton_adapter(unit_residuals, flat, prec, gauss, 1.0, 1e-6, iterations=8, trust=1e9,
                             differences=differences)(z0, std)
    torch.testing.assert_close(many[:, 0], c, atol=1e-6, rtol=0)
    torch.testing.assert_close(s[:, 0], torch.ones(n, dtype=torch.float64), atol=0.01, rtol=0)  # atan'(0) = 1: unit curvature
    with pytest.raises(ValueError, match="iterations must be"):
        newton_adapter(unit_residuals, flat, prec, gauss, 1.0, 1e-6, iterations=0)
