"""The mixture latent prior (``VAEConfig.latent_prior = "mixture"``, ``inference/latent_prior.py``) and the
identity decoder: its density and draws, its bounds, its checkpoint, the refinement under it."""
import math

import pytest
import torch
from bayes_inverse.inference.belief import Belief
from bayes_inverse.inference.checkpoints import load_model, save_model
from bayes_inverse.inference.refinement import RefinementConfig, refine_posterior
from bayes_inverse.inference.training.train import feature_statistics
from bayes_inverse.inference.vae import StructuredVAE, VAEConfig


def test_mixture_prior_density_and_draws(eb_vae, eb_prior):
    z = torch.linspace(-3, 3, 7)[:, None]
    w, m, s = eb_prior[0].exp(), eb_prior[1][:, 0], eb_prior[2][:, 0]
    by_hand = torch.log((w * torch.exp(-0.5 * ((z - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))).sum(-1))
    torch.testing.assert_close(eb_vae.log_prior(z), by_hand)
    g = torch.Generator().manual_seed(0)
    draws = eb_vae.prior_latents(torch.randn(200_000, 1, generator=g), torch.rand(200_000, generator=g))[:, 0]
    low = draws < 0
    assert abs(float(low.double().mean()) - 0.3) < 0.005
    assert abs(float(draws[low].mean()) + 0.8) < 0.005 and abs(float(draws[~low].std()) - 0.3) < 0.005
    # the prior of the hidden parameters is the mixture squashed onto the box (identity decoder)
    theta = Belief(eb_vae).prior_samples(50_000, torch.Generator().manual_seed(1))
    torch.testing.assert_close(eb_vae.latent_of(theta.clamp(eb_vae.box_low + 1e-4, eb_vae.box_high - 1e-4)).mean(),
                               torch.tensor(0.3 * -0.8 + 0.7 * 0.9), atol=0.02, rtol=0)


def test_a_normal_prior_keeps_its_draws_and_density(highway_vae):
    eps = torch.randn(5, 3, 1)
    assert highway_vae.prior_latents(eps) is eps  # the paper's models draw exactly as before
    torch.testing.assert_close(highway_vae.log_prior(eps), (-0.5 * eps**2 - 0.5 * math.log(2 * math.pi)).sum(-1))
    # Belief's prior samples are the decoded N(0, I) draws of the same generator, nothing drawn besides
    g = torch.Generator().manual_seed(4)
    got = Belief(highway_vae).prior_samples(50, g)
    with torch.no_grad():
        want = highway_vae.decode(torch.randn(50, 1, generator=torch.Generator().manual_seed(4)))
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    alone = torch.Generator().manual_seed(4)
    torch.randn(50, 1, generator=alone)
    assert torch.equal(g.get_state(), alone.get_state())


def test_set_latent_prior_rejects_bad_components(eb_vae, highway_vae, eb_prior):
    with pytest.raises(ValueError, match="needs log_weights"):
        eb_vae.set_latent_prior(torch.zeros(3), torch.zeros(3, 1), torch.ones(3, 1))
    with pytest.raises(ValueError, match="sum to 1"):
        eb_vae.set_latent_prior(torch.zeros(2), torch.zeros(2, 1), torch.ones(2, 1))
    with pytest.raises(ValueError, match="stds positive"):
        eb_vae.set_latent_prior(eb_prior[0], eb_prior[1], -eb_prior[2])
    with pytest.raises(ValueError, match="latent_prior 'mixture'"):
        highway_vae.set_latent_prior(*eb_prior)
    with pytest.raises(ValueError, match="one uniform draw"):
        eb_vae.prior_latents(torch.zeros(4, 1))
    torch.testing.assert_close(eb_vae.prior_means, eb_prior[1])  # a refused call changed nothing
    with pytest.raises(ValueError, match="latent_dim must be 1"):
        StructuredVAE(eb_vae.scenario, VAEConfig(latent_dim=3, decoder="identity"))


def test_the_elbo_charges_the_mixture_prior(eb_vae, highway_data, batch):
    w, before, known = batch(highway_data, [3, 40, 77])
    eps = torch.randn(3, 1, generator=torch.Generator().manual_seed(2))
    t = eb_vae.elbo(w, before, known, eps=eps)
    mu, std = eb_vae.encode(w)
    z = mu + std * eps
    log_q = (-0.5 * eps**2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
    torch.testing.assert_close(t.kl, (log_q - eb_vae.log_prior(z)).detach())
    torch.testing.assert_close(t.theta_hidden, eb_vae.squash(z).detach())


def test_the_mixture_posterior_charges_the_mixture_prior(highway, highway_data, batch, eb_prior):
    """The bound's value, written out with the mixture prior's density, from its own samples."""
    from bayes_inverse.inference.vae import mixture_log_density as q_density

    w, before, known = batch(highway_data, [3, 40])
    stats = feature_statistics(highway_data.windows)
    torch.manual_seed(0)
    model = StructuredVAE(highway, VAEConfig(latent_dim=1, decoder="identity", latent_prior="mixture", posterior_components=2),
                          *stats)
    model.set_latent_prior(*eb_prior)
    t = model.elbo(w, before, known, generator=torch.Generator().manual_seed(5))
    z = model.latent_of(t.theta_hidden.clamp(model.box_low + 1e-6, model.box_high - 1e-6))  # the samples, (2, 2, 1)
    log_w, mu, std = model.encode_mixture(w)
    kl = q_density(z, log_w, mu, std) - model.log_prior(z)
    torch.testing.assert_close(t.kl, (log_w.exp() * kl).sum(-1).detach(), atol=1e-4, rtol=1e-4)
    assert torch.isfinite(t.loss)


def test_saved_and_loaded_the_prior_is_the_same(eb_vae, tmp_path):
    path = save_model(eb_vae, tmp_path / "eb.pt")
    back = load_model(path)
    assert back.config.latent_prior == "mixture" and back.config.decoder == "identity"
    for name in ("prior_log_weights", "prior_means", "prior_stds"):
        torch.testing.assert_close(getattr(back, name), getattr(eb_vae, name))


def test_refinement_targets_the_posterior_under_the_mixture_prior(eb_vae, highway_data, batch):
    """Importance sampling with the mixture prior as target: against quadrature over the 1-d
    latent of ``prior(z) p(y | squash(z))``."""
    idx = [3, 40, 77]
    w, before, known = batch(highway_data, idx)
    z = torch.linspace(-3, 3, 1201, dtype=torch.float64)
    theta = eb_vae.decode(z[:, None].float()).double()
    rep = lambda t: t.repeat_interleave(len(z), 0)  # noqa: E731
    with torch.no_grad():
        pred, sol = eb_vae.predict(theta.repeat(len(idx), 1), rep(before), rep(known))
    assert sol.converged.all()
    err = eb_vae.normalize(pred) - eb_vae.normalize(rep(w).to(pred.dtype))
    log_post = (-(err**2).sum((-1, -2)) / (2 * eb_vae.config.likelihood_variance)).view(len(idx), -1) + eb_vae.log_prior(z[:, None]).double()
    pw = torch.softmax(log_post, -1)
    exact = (pw * theta[:, 0]).sum(-1)
    spread = ((pw * theta[:, 0] ** 2).sum(-1) - exact**2).clamp(min=0).sqrt()
    post = refine_posterior(eb_vae, w, before, known, RefinementConfig(proposals=1024, widen=3.0, prior_share=0.5),
                            generator=torch.Generator().manual_seed(1))
    assert post.converged.all()
    tol = 5 * spread / post.effective_sample_size.sqrt() + 1e-3
    assert ((post.mean()[:, 0] - exact).abs() <= tol).all(), (post.mean(), exact, tol)
