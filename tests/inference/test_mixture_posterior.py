"""The K-component posterior of the VAE (``VAEConfig.posterior_components``)."""
import dataclasses

import numpy as np
import pytest
import torch
from bayes_inverse.inference import load_model, save_model
from bayes_inverse.inference.belief import Belief
from bayes_inverse.inference.training.train import TrainConfig, feature_statistics, train
from bayes_inverse.inference.vae import StructuredVAE, VAEConfig, mixture_log_density


@pytest.fixture()
def mixture_vae(highway, highway_data):
    torch.manual_seed(0)
    mean, std = feature_statistics(highway_data.windows)
    return StructuredVAE(highway, VAEConfig(latent_dim=1, posterior_components=2), mean, std)


def _fix_encoder(model, logits, means, stds):
    """Make the encoder ignore its input: weights ``softmax(logits)``, the given means and stds."""
    last = model.encoder[-1]
    raw = [float(np.log(np.expm1(s))) for s in stds]  # softplus^-1
    with torch.no_grad():
        last.weight.zero_()
        # layout: K logits, then per component (mu, raw std) of the 1-d latent
        last.bias.copy_(torch.tensor([*logits, means[0], raw[0], means[1], raw[1]]))


def test_mixture_log_density_is_the_mixtures():
    g = torch.Generator().manual_seed(0)
    log_w = torch.log_softmax(torch.randn(3, 2, generator=g), -1)
    mu, std = torch.randn(3, 2, 4, generator=g), torch.rand(3, 2, 4, generator=g) + 0.3
    z = torch.randn(3, 5, 4, generator=g)
    ref = torch.distributions.MixtureSameFamily(torch.distributions.Categorical(logits=log_w),
                                                torch.distributions.Independent(torch.distributions.Normal(mu, std), 1))
    torch.testing.assert_close(mixture_log_density(z, log_w, mu, std), ref.log_prob(z.transpose(0, 1)).transpose(0, 1))


def test_one_component_is_the_plain_gaussian(highway_vae, highway_data):
    log_w, mu, std = highway_vae.encode_mixture(torch.as_tensor(highway_data.windows[:4]))
    assert log_w.shape == (4, 1) and (log_w == 0).all()
    m1, s1 = highway_vae.encode(torch.as_tensor(highway_data.windows[:4]))
    torch.testing.assert_close(mu[:, 0], m1, atol=0, rtol=0)
    torch.testing.assert_close(std[:, 0], s1, atol=0, rtol=0)


def test_mixture_elbo_enumerates_the_components(mixture_vae, highway_data, batch):
    w, before, theta = batch(highway_data, np.arange(0, 200, 20))
    B = len(w)
    _fix_encoder(mixture_vae, [0.0, np.log(3.0)], [-1.0, 1.0], [0.2, 0.3])
    eps = torch.randn(B, 2, 1, generator=torch.Generator().manual_seed(0))
    terms = mixture_vae.elbo(w, before, theta, eps=eps)
    assert terms.converged.all() and terms.solution.unknowns.shape[0] == 2 * B and terms.theta_hidden.shape == (B, 2, 1)
    # per window: sum_k pi_k (recon_k + log q(z_k) - log p(z_k)), each component's game solved at its own sample
    z = torch.tensor([-1.0, 1.0])[None, :, None] + torch.tensor([0.2, 0.3])[None, :, None] * eps
    for k in range(2):
        pred, _ = mixture_vae.predict(mixture_vae.decode(z[:, k]), before, theta)
        err = mixture_vae.normalize(pred) - mixture_vae.normalize(w.double())
        rk = (err**2).sum((-1, -2)) / (2 * mixture_vae.config.likelihood_variance)
        # (the float32 decoder rounds a (B, K) batch differently from a (B,) one: 1e-7 in theta)
        torch.testing.assert_close(terms.solution.states[k::2], _.states, atol=1e-5, rtol=0)
        if k == 0:
            recon = 0.25 * rk
        else:
            recon = recon + 0.75 * rk
    torch.testing.assert_close(terms.reconstruction, recon, rtol=1e-4, atol=1e-5)
    terms.loss.backward()
    logits_grad = mixture_vae.encoder[-1].bias.grad[:2]
    assert torch.isfinite(logits_grad).all() and logits_grad.abs().sum() > 0  # the weights are trained too


def test_mixture_posterior_samples_follow_the_weights(mixture_vae, highway_data):
    _fix_encoder(mixture_vae, [0.0, np.log(3.0)], [-3.0, 3.0], [0.1, 0.1])
    b = Belief(mixture_vae, num_samples=4000)
    w = torch.as_tensor(highway_data.windows[:2])
    s = b.posterior_samples(w, generator=torch.Generator().manual_seed(0))
    lo, hi = mixture_vae.decode(torch.tensor([[-3.0]])), mixture_vae.decode(torch.tensor([[3.0]]))
    near_hi = (s - hi).abs() < (s - lo).abs()
    assert abs(near_hi.double().mean().item() - 0.75) < 0.03
    again = b.posterior_samples(w, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(s, again, atol=0, rtol=0)


def test_mixture_model_round_trips_and_trains(tmp_path, mixture_vae, highway_data):
    back = load_model(save_model(mixture_vae, tmp_path / "m.pt"))
    w = torch.as_tensor(highway_data.windows[:3])
    assert back.config.posterior_components == 2
    for a, b in zip(back.encode_mixture(w), mixture_vae.encode_mixture(w)):
        torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="encode_mixture"):
        back.encode(w)
    with pytest.raises(ValueError, match="posterior_components"):
        StructuredVAE(mixture_vae.scenario, dataclasses.replace(mixture_vae.config, posterior_components=0))
    path = highway_data.save(tmp_path / "h.npz")
    out = train(TrainConfig(str(path), epochs=2, batch_size=64, lr=3e-3, val_windows=64, vae={"posterior_components": 2}),
                tmp_path / "run", progress=False)
    assert load_model(out["model_path"]).config.posterior_components == 2
    h = out["history"]
    assert h[0]["val_unconverged"] == 0 and h[-1]["val_loss"] < h[0]["val_loss"]  # the mixture's ELBO trains
