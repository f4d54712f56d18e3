"""``VAEConfig.free_bits``: the training loss charges each latent dimension's batch-mean KL only
above a floor, so a dimension may carry that much information for free."""
import dataclasses

import numpy as np
import pytest
import torch
from bayes_inverse.inference import load_model, save_model
from bayes_inverse.inference.train import TrainConfig, train
from bayes_inverse.inference.vae import StructuredVAE, VAEConfig


def _twin(model, **changes):
    twin = StructuredVAE(model.scenario, dataclasses.replace(model.config, **changes), model.feature_mean, model.feature_std)
    twin.load_state_dict(model.state_dict())
    return twin


def test_loss_charges_kl_above_the_floor_only(highway_vae, highway_data, batch):
    w, before, theta = batch(highway_data, np.arange(0, 120, 20))
    eps = torch.randn(len(w), 1, generator=torch.Generator().manual_seed(0))
    plain = highway_vae.elbo(w, before, theta, eps=eps)
    assert plain.converged.all()
    kl_mean, rec_mean = float(plain.kl.double().mean()), float(plain.reconstruction.mean())
    torch.testing.assert_close(plain.loss.item(), rec_mean + kl_mean)
    # a floor above the batch's KL: the KL term is the constant floor, its gradient gone
    high = _twin(highway_vae, free_bits=kl_mean + 1.0)
    t = high.elbo(w, before, theta, eps=eps)
    torch.testing.assert_close(t.loss.item(), rec_mean + kl_mean + 1.0)
    torch.testing.assert_close(t.kl, plain.kl)  # the reported KL is the true one
    # a floor below it: the same loss as without free bits (one latent dimension here)
    low = _twin(highway_vae, free_bits=kl_mean / 2)
    torch.testing.assert_close(low.elbo(w, before, theta, eps=eps).loss.item(), plain.loss.item())
    # the encoder's gradient under the high floor is the reconstruction's alone
    high.zero_grad()
    high.elbo(w, before, theta, eps=eps).loss.backward()
    highway_vae.zero_grad()
    _recon_loss(highway_vae, w, before, theta, eps).backward()
    torch.testing.assert_close(high.encoder[-1].weight.grad, highway_vae.encoder[-1].weight.grad)


def _recon_loss(m, w, before, theta, eps):
    """The mean reconstruction term with gradients (``ELBOTerms.reconstruction`` is detached)."""
    mu, std = m.encode(w)
    pred, _ = m.predict(m.decode(m.sample_latent(mu, std, eps)), before, theta)
    err = m.normalize(pred) - m.normalize(w.to(pred.dtype))
    return ((err**2).sum((-1, -2)) / (2 * m.config.likelihood_variance)).mean()


def test_bad_settings_are_refused(highway_vae):
    with pytest.raises(ValueError, match="free_bits must be >= 0"):
        StructuredVAE(highway_vae.scenario, VAEConfig(latent_dim=1, free_bits=-0.1))
    with pytest.raises(ValueError, match="single-component"):
        StructuredVAE(highway_vae.scenario, VAEConfig(latent_dim=1, free_bits=0.5, posterior_components=2))


def test_free_bits_round_trip_and_train(tmp_path, highway_vae, highway_data):
    assert load_model(save_model(_twin(highway_vae, free_bits=0.25), tmp_path / "m.pt")).config.free_bits == 0.25
    path = highway_data.save(tmp_path / "h.npz")
    out = train(TrainConfig(str(path), epochs=1, batch_size=64, val_windows=64, free_bits=0.25), tmp_path / "run", progress=False)
    assert load_model(out["model_path"]).config.free_bits == 0.25
    assert np.isfinite(out["history"][-1]["val_loss"])
    from bayes_inverse.inference.train import main

    with pytest.raises(SystemExit):
        main(["--dataset", str(path), "--free-bits", "-1"])
