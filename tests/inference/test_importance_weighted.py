"""The importance-weighted training bound of the VAE (``VAEConfig.importance_samples``)."""
import math

import numpy as np
import pytest
import torch
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.train import TrainConfig, feature_statistics, train
from bayes_inverse.inference.vae import StructuredVAE, VAEConfig


@pytest.fixture()
def iw_vae(highway, highway_data):
    torch.manual_seed(0)
    mean, std = feature_statistics(highway_data.windows)
    return StructuredVAE(highway, VAEConfig(latent_dim=1, importance_samples=3), mean, std)


def _log_weights(model, w, before, theta, eps, fixed_q: bool = False):
    """``log p(y | z_j) + log N(z_j) - log q(z_j | y)`` per window and sample, one solve per sample
    (``fixed_q``: ``log q`` with its parameters held fixed, so that ``log w_j`` depends on the
    encoder through ``z_j = mu + std eps_j`` only: the doubly reparameterized estimator's)."""
    mu, std = model.encode(w)
    q = torch.distributions.Normal(mu.detach(), std.detach()) if fixed_q else torch.distributions.Normal(mu, std)
    out = []
    for j in range(eps.shape[1]):
        z = mu + std * eps[:, j]
        pred, _ = model.predict(model.decode(z), before, theta)
        err = model.normalize(pred) - model.normalize(w.double())
        recon = (err**2).sum((-1, -2)) / (2 * model.config.likelihood_variance)
        log_q = q.log_prob(z).sum(-1)
        log_p = torch.distributions.Normal(0.0, 1.0).log_prob(z).sum(-1)
        out.append(-recon + (log_p - log_q).double())
    return torch.stack(out, -1)


def test_bound_is_the_log_mean_of_the_importance_weights(iw_vae, highway_data, batch):
    w, before, theta = batch(highway_data, np.arange(0, 200, 20))
    B = len(w)
    eps = torch.randn(B, 3, 1, generator=torch.Generator().manual_seed(0))
    terms = iw_vae.elbo(w, before, theta, eps=eps)
    assert terms.converged.all() and terms.solution.unknowns.shape[0] == 3 * B and terms.theta_hidden.shape == (B, 3, 1)
    log_w = _log_weights(iw_vae, w, before, theta, eps)
    bound = torch.logsumexp(log_w, -1) - math.log(3)
    torch.testing.assert_close(terms.loss.double(), -bound.mean(), rtol=1e-4, atol=1e-5)
    # tighter than the ELBO of the same samples (Jensen), and equal to it with k = 1
    assert (bound >= log_w.mean(-1) - 1e-9).all()
    one = iw_vae.elbo(w, before, theta, eps=eps[:, 0], importance_samples=1)
    mu, std = iw_vae.encode(w)
    kl = 0.5 * (mu**2 + std**2 - 1 - 2 * torch.log(std)).sum(-1)
    torch.testing.assert_close(one.kl, kl.detach())
    terms.loss.backward()
    for net in (iw_vae.encoder, iw_vae.decoder):
        g = torch.cat([p.grad.flatten() for p in net.parameters()])
        assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_a_window_is_its_own_problem(iw_vae, highway_data, batch):
    """A window's bound does not depend on the others in its batch: alone vs batched."""
    w, before, theta = batch(highway_data, np.arange(0, 120, 15))
    eps = torch.randn(len(w), 3, 1, generator=torch.Generator().manual_seed(1))
    full = _log_weights(iw_vae, w, before, theta, eps)
    alone = iw_vae.elbo(w[3:4], before[3:4], theta[3:4], eps=eps[3:4])
    torch.testing.assert_close(alone.loss.double(), -(torch.logsumexp(full[3], -1) - math.log(3)), rtol=1e-4, atol=1e-5)


def test_bad_settings_are_refused(highway, highway_vae, highway_data, batch):
    with pytest.raises(ValueError, match="importance_samples must be an integer >= 1"):
        StructuredVAE(highway, VAEConfig(latent_dim=1, importance_samples=0))
    with pytest.raises(ValueError, match="single-component posterior"):
        StructuredVAE(highway, VAEConfig(latent_dim=1, importance_samples=2, posterior_components=2))
    w, before, theta = batch(highway_data, np.arange(2))
    with pytest.raises(ValueError, match=r"eps must have shape \(2, 4, 1\)"):
        highway_vae.elbo(w, before, theta, eps=torch.zeros(2, 1), importance_samples=4)


@pytest.mark.parametrize("encoder_bound", ["", "elbo", "dreg"])
def test_training_with_the_bound_runs_and_keeps_the_elbo_as_validation(tmp_path, highway_data, encoder_bound):
    path = highway_data.save(tmp_path / "hw.npz")
    out = train(TrainConfig(str(path), epochs=1, batch_size=64, val_windows=32, importance_samples=2,
                            encoder_bound=encoder_bound), tmp_path / "run", progress=False)
    h = out["history"][-1]
    assert math.isfinite(h["train_loss"]) and math.isfinite(h["val_loss"])
    assert h["val_loss"] == pytest.approx(h["val_reconstruction"] + h["val_kl"], rel=1e-6)
    assert load_model(out["model_path"]).config.encoder_bound == (encoder_bound or "iwae")  # saved with the model


def _grads(net, loss):
    return torch.cat([g.flatten() for g in torch.autograd.grad(loss, list(net.parameters()), retain_graph=True)])


def _assert_same_gradient(a, b, tol=3e-5):
    """Two float32 gradients of one quantity computed along different graphs: equal up to
    roundoff (2e-6 of the norm here), measured on the whole vector (one entry's relative error reaches 2e-4 on some
    CPUs, e.g. AMD EPYC against Intel Xeon)."""
    assert float((a - b).norm() / b.norm()) < tol, f"relative difference {float((a - b).norm() / b.norm()):.2e} >= {tol}"


def test_elbo_encoder_gets_the_elbo_gradient_and_the_decoder_the_iw_one(iw_vae, highway, highway_data, batch):
    """``encoder_bound="elbo"``: the loss's value is the IW bound; its gradient is the IW bound's for
    the decoder's weights and the ELBO's (of the same samples) for the encoder's."""
    w, before, theta = batch(highway_data, np.arange(0, 200, 25))
    eps = torch.randn(len(w), 3, 1, generator=torch.Generator().manual_seed(2))
    mixed = StructuredVAE(highway, VAEConfig(latent_dim=1, importance_samples=3, encoder_bound="elbo"),
                          iw_vae.feature_mean, iw_vae.feature_std)
    mixed.load_state_dict(iw_vae.state_dict())
    terms = mixed.elbo(w, before, theta, eps=eps)
    iw = iw_vae.elbo(w, before, theta, eps=eps)
    assert terms.converged.all()
    torch.testing.assert_close(terms.loss, iw.loss)
    elbo = -_log_weights(iw_vae, w, before, theta, eps).mean()  # the ELBO of the same samples, per-sample solves
    _assert_same_gradient(_grads(mixed.decoder, terms.loss), _grads(iw_vae.decoder, iw.loss))
    g_enc = _grads(mixed.encoder, terms.loss)
    _assert_same_gradient(g_enc, _grads(iw_vae.encoder, elbo).to(g_enc))
    other = _grads(iw_vae.encoder, iw.loss)
    assert float((g_enc - other).norm() / other.norm()) > 1e-2  # not the IW bound's
    with torch.no_grad():  # evaluating the bound without gradients: the same value
        torch.testing.assert_close(mixed.elbo(w, before, theta, eps=eps).loss, iw.loss.detach())
    mixed.decoder.requires_grad_(False)  # a frozen decoder: the encoder still gets the ELBO's gradient
    torch.testing.assert_close(_grads(mixed.encoder, mixed.elbo(w, before, theta, eps=eps).loss), g_enc)
    with pytest.raises(ValueError, match="encoder_bound must be one of"):
        StructuredVAE(highway, VAEConfig(latent_dim=1, importance_samples=3, encoder_bound="iw"))


def _with_encoder_bound(model, highway, encoder_bound):
    other = StructuredVAE(highway, VAEConfig(latent_dim=1, importance_samples=3, encoder_bound=encoder_bound),
                          model.feature_mean, model.feature_std)
    other.load_state_dict(model.state_dict())
    return other


def test_dreg_encoder_gets_the_doubly_reparameterized_gradient(iw_vae, highway, highway_data, batch):
    """``encoder_bound="dreg"``: the loss's value and the decoder's gradient are the IW bound's; the
    encoder's gradient is ``sum_j sg(wbar_j^2) d log w_j / d phi`` with ``log q``'s parameters held
    fixed inside ``log w_j`` (Tucker et al., 2019, eq. 8), here against per-sample solves."""
    w, before, theta = batch(highway_data, np.arange(0, 200, 25))
    eps = torch.randn(len(w), 3, 1, generator=torch.Generator().manual_seed(3))
    dreg = _with_encoder_bound(iw_vae, highway, "dreg")
    terms = dreg.elbo(w, before, theta, eps=eps)
    iw = iw_vae.elbo(w, before, theta, eps=eps)
    assert terms.converged.all()
    torch.testing.assert_close(terms.loss, iw.loss)
    _assert_same_gradient(_grads(dreg.decoder, terms.loss), _grads(iw_vae.decoder, iw.loss))
    # the estimator written out: log w_j with log q(z_j; sg(mu), sg(std)), z_j = mu + std eps_j reparameterized
    log_w = _log_weights(iw_vae, w, before, theta, eps, fixed_q=True)
    wbar = torch.softmax(log_w.detach(), -1)
    surrogate = -(wbar**2 * log_w).sum(-1).mean()
    g_enc = _grads(dreg.encoder, terms.loss)
    _assert_same_gradient(g_enc, _grads(iw_vae.encoder, surrogate).to(g_enc))
    other = _grads(iw_vae.encoder, iw.loss)
    assert float((g_enc - other).norm() / other.norm()) > 1e-2  # not the plain estimator
    with torch.no_grad():
        torch.testing.assert_close(dreg.elbo(w, before, theta, eps=eps).loss, iw.loss.detach())


def test_dreg_is_unbiased(iw_vae, highway, highway_data, batch):
    """Both estimators of the IW bound's gradient in the posterior's mean and std agree in
    expectation (one window, 600 independent draws of ``eps``: each copy of the window in the batch is
    one draw). (Its lower variance holds near the posterior, where ``log w`` is flat in ``z``, not at
    this random initialization: not asserted.)"""
    R = 600
    w, before, theta = batch(highway_data, np.full(R, 40))
    eps = torch.randn(R, 3, 1, generator=torch.Generator().manual_seed(4))
    draws = {}
    for bound in ("iwae", "dreg"):
        model = _with_encoder_bound(iw_vae, highway, bound)
        with torch.no_grad():
            mu0, std0 = model.encode(w)
        mu, std = mu0.clone().requires_grad_(), std0.clone().requires_grad_()
        model.encode = lambda windows, *context, mu=mu, std=std: (mu, std)
        terms = model.elbo(w, before, theta, eps=eps)
        assert terms.converged.all()
        g_mu, g_std = torch.autograd.grad(terms.loss * R, [mu, std])
        draws[bound] = torch.cat([g_mu, g_std], -1).double()  # (R, 2): one draw of the estimator per copy
    d, i = draws["dreg"], draws["iwae"]
    se = ((d.var(0) + i.var(0)) / R).sqrt()
    assert ((d.mean(0) - i.mean(0)).abs() < 4 * se).all(), (d.mean(0), i.mean(0), se)
    assert not torch.allclose(d, i)  # different estimators, draw by draw
