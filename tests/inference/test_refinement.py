"""The importance-sampling refinement of the amortized posterior (``inference/refinement.py``)."""
import math

import pytest
import torch
from bayes_inverse.inference.refinement import (
    RefinementConfig,
    WeightedPosterior,
    proposal_log_density,
    refine_posterior,
)
from bayes_inverse.solver import SolverOptions

from bayes_inverse.seeding import EpisodeStreams


def _exact_posterior_mean(model, windows, before, known, points: int = 801, half_width: float = 6.0):
    """``E[theta | y]`` of the model's posterior over its 1-d latent (prior N(0, 1)) by quadrature."""
    z = torch.linspace(-half_width, half_width, points, dtype=torch.float64)
    B = windows.shape[0]
    theta = model.decode(z[:, None].float()).double()  # (P, 1)
    rep = lambda t: t.repeat_interleave(points, 0)  # noqa: E731
    with torch.no_grad():
        pred, sol = model.predict(theta.repeat(B, 1), rep(before), rep(known))
    assert sol.converged.all()
    err = model.normalize(pred) - model.normalize(rep(windows).to(pred.dtype))
    log_post = (-(err**2).sum((-1, -2)) / (2 * model.config.likelihood_variance)).view(B, points) - 0.5 * z**2
    w = torch.softmax(log_post, -1)
    return (w[..., None] * theta[None]).sum(1), ((w[..., None] * theta[None] ** 2).sum(1)).sqrt()


def test_refined_posterior_converges_to_the_exact_one_whatever_the_proposal(highway_vae, highway_data, batch):
    """Self-normalized importance sampling is consistent: two quite different proposals (the
    default, and q widened 3x with half the proposals from the prior) both give the quadrature
    posterior mean of the model's own posterior, within Monte Carlo error. (The untrained
    encoder's q misses most of the posterior of some windows: the defensive mixture is what
    keeps the weights usable there.)"""
    idx = [3, 40, 77]
    w, before, known = batch(highway_data, idx)
    exact, second = _exact_posterior_mean(highway_vae, w, before, known)
    for cfg in (RefinementConfig(proposals=1024),
                RefinementConfig(proposals=1024, widen=3.0, prior_share=0.5)):
        post = refine_posterior(highway_vae, w, before, known, cfg, generator=torch.Generator().manual_seed(1))
        assert post.converged.all()
        torch.testing.assert_close(post.weights.sum(-1), torch.ones(3, dtype=torch.float64))
        spread = (second**2 - exact**2).clamp(min=0).sqrt()[:, 0]  # posterior std
        tol = 5 * spread / post.effective_sample_size.sqrt() + 1e-3
        assert ((post.mean()[:, 0] - exact[:, 0]).abs() <= tol).all(), (post.mean(), exact, tol)


def test_a_window_is_refined_the_same_alone_or_batched(highway_vae, highway_data, batch):
    idx = [5, 21, 60, 90]
    w, before, known = batch(highway_data, idx)
    seeds = [11, 12, 13, 14]
    cfg = RefinementConfig(proposals=16, batch=7)  # solver calls that cut across windows
    together = refine_posterior(highway_vae, w, before, known, cfg, generator=EpisodeStreams(seeds))
    for i in range(len(idx)):
        alone = refine_posterior(highway_vae, w[i : i + 1], before[i : i + 1], known[i : i + 1], cfg,
                                 generator=EpisodeStreams(seeds[i : i + 1]))
        torch.testing.assert_close(alone.samples[0], together.samples[i], rtol=0, atol=1e-12)
        # the solves agree to rounding (the solver's own batch-independence test: states to 1e-7)
        torch.testing.assert_close(alone.weights[0], together.weights[i], rtol=1e-6, atol=1e-12)


def test_proposal_density_is_the_defensive_mixture():
    g = torch.Generator().manual_seed(0)
    log_w = torch.log_softmax(torch.randn(2, 3, generator=g, dtype=torch.float64), -1)
    mu = torch.randn(2, 3, 2, generator=g, dtype=torch.float64)
    std = torch.rand(2, 3, 2, generator=g, dtype=torch.float64) + 0.2
    z = torch.randn(2, 5, 2, generator=g, dtype=torch.float64)
    normal = lambda x, m, s: torch.exp(-0.5 * ((x - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))  # noqa: E731
    q = (log_w.exp()[:, None, :] * normal(z[:, :, None], mu[:, None], std[:, None]).prod(-1)).sum(-1)
    prior = normal(z, 0.0, 1.0).prod(-1)
    for a in (0.0, 0.3, 1.0):
        torch.testing.assert_close(proposal_log_density(z, log_w, mu, std, a), torch.log((1 - a) * q + a * prior))


def test_failed_solves_get_no_weight(highway_vae, highway_data, batch):
    w, before, known = batch(highway_data, [3, 40])
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    capped = SolverOptions(max_iter=5, retry=False)  # too few iterations for some of the proposals
    post = refine_posterior(highway_vae, w, before, known, RefinementConfig(proposals=32), generator=g(), solver_options=capped)
    assert (~post.converged).any() and post.converged.any(-1).all()
    assert (post.weights[~post.converged] == 0).all()
    assert torch.isinf(post.log_likelihood[~post.converged]).all()
    torch.testing.assert_close(post.weights.sum(-1), torch.ones(2, dtype=torch.float64))
    # no proposal converged: equal weights, and ``converged`` says so
    none = refine_posterior(highway_vae, w, before, known, RefinementConfig(proposals=32), generator=g(),
                            solver_options=SolverOptions(max_iter=1, retry=False))
    assert not none.converged.any()
    torch.testing.assert_close(none.weights, torch.full((2, 32), 1 / 32, dtype=torch.float64))


def test_resampling_follows_the_weights():
    samples = torch.tensor([[[0.0], [1.0], [2.0]]], dtype=torch.float64)
    weights = torch.tensor([[0.7, 0.0, 0.3]], dtype=torch.float64)
    post = WeightedPosterior(samples, weights, torch.zeros(1, 3), torch.ones(1, 3, dtype=torch.bool))
    draws = post.resample(20000, torch.Generator().manual_seed(0))[0, :, 0]
    assert draws.shape == (20000,) and not (draws == 1).any()
    assert abs(float((draws == 0).double().mean()) - 0.7) < 0.02
    assert post.effective_sample_size.item() == pytest.approx(1 / 0.58)


def test_bad_settings_and_inputs_are_refused(highway_vae, highway_data, batch):
    for bad in (dict(proposals=1), dict(widen=0.0), dict(prior_share=1.5), dict(batch=0)):
        with pytest.raises(ValueError, match="RefinementConfig"):
            RefinementConfig(**bad)
    w, before, known = batch(highway_data, [0, 1])
    with pytest.raises(ValueError, match="one row per window"):
        refine_posterior(highway_vae, w, before[:1], known)
