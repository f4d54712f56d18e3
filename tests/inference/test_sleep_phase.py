"""The encoder trained on the model's own simulations (``inference/sleep_phase.py``)."""
import json
import math

import pytest
import torch
from bayes_inverse.inference.checkpoints import load_model, save_model
from bayes_inverse.inference.sleep_phase import (
    SleepPhaseConfig,
    main,
    posterior_nll,
    simulate,
    train_encoder,
    with_posterior_components,
)
from bayes_inverse.inference.train import feature_statistics
from bayes_inverse.inference.vae import StructuredVAE, VAEConfig

PRIOR = (torch.log(torch.tensor([0.4, 0.6])), torch.tensor([[-0.8], [0.9]]), torch.tensor([[0.25], [0.3]]))


def eb_model(highway, data, k=1):
    torch.manual_seed(0)
    cfg = VAEConfig(latent_dim=1, decoder="identity", latent_prior="mixture", prior_components=2, posterior_components=k,
                    likelihood_variance=0.1)
    model = StructuredVAE(highway, cfg, *feature_statistics(data.windows))
    model.set_latent_prior(*PRIOR)
    return model


def test_simulations_are_the_models_predictions_whatever_the_batch(highway, highway_data):
    model = eb_model(highway, highway_data)
    sims = simulate(model, highway_data, 40, torch.Generator().manual_seed(3), solve_batch=40)
    again = simulate(model, highway_data, 40, torch.Generator().manual_seed(3), solve_batch=7)
    assert sims["converged"].all()
    for key in ("z", "mean", "rows"):
        torch.testing.assert_close(sims[key], again[key], rtol=0, atol=0)
    # one of them alone: the model's prediction from that training window's start
    r = int(sims["rows"][5])
    known = highway.known_parameters(torch.as_tensor(highway_data.theta[r : r + 1], dtype=torch.float64))
    with torch.no_grad():
        pred, _ = model.predict(model.decode(sims["z"][5:6]), torch.as_tensor(highway_data.before[r : r + 1]), known)
    torch.testing.assert_close(sims["mean"][5:6], model.normalize(pred.float()), rtol=0, atol=1e-5)
    # the latents are the prior's draws (after the windows' draws, from the same generator)
    g = torch.Generator().manual_seed(3)
    torch.testing.assert_close(sims["rows"], torch.randint(len(highway_data), (40,), generator=g), rtol=0, atol=0)
    torch.testing.assert_close(sims["z"], model.draw_prior_latents(g, 40, 1)[:, 0].float(), rtol=0, atol=0)


def test_posterior_nll_is_the_encoders_mixture_density(highway, highway_data):
    model = eb_model(highway, highway_data, k=2)
    y = torch.as_tensor(highway_data.windows[:6], dtype=torch.float32)
    z = torch.randn(6, 1)
    log_w, mu, std = model.encode_mixture(y)
    dens = (log_w.exp() * torch.exp(-0.5 * ((z - mu[..., 0]) / std[..., 0]) ** 2) / (std[..., 0] * math.sqrt(2 * math.pi))).sum(-1)
    torch.testing.assert_close(posterior_nll(model, y, z), -torch.log(dens))


def test_sleep_phase_recovers_the_latents_and_keeps_the_generative_model(highway, highway_data):
    model = with_posterior_components(eb_model(highway, highway_data), 2)
    assert model.config.posterior_components == 2
    kept = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("encoder.")}
    enc0 = [p.detach().clone() for p in model.encoder.parameters()]
    cfg = SleepPhaseConfig(simulations=3000, epochs=15, batch_size=256, lr=3e-3)
    record = train_encoder(model, highway_data, cfg, torch.Generator().manual_seed(0))
    assert record["converged"] == 3000 and len(record["history"]) == 15
    assert record["history"][-1]["val_nll"] < record["history"][0]["val_nll"] - 0.3
    for k, v in model.state_dict().items():
        if k in kept:
            torch.testing.assert_close(v, kept[k], rtol=0, atol=0, msg=k)
    assert any(not torch.equal(a, b) for a, b in zip(enc0, model.encoder.parameters()))
    # fresh simulations: the posterior mean is far closer to the latent than the prior's mean is
    sims = simulate(model, highway_data, 600, torch.Generator().manual_seed(11))
    noise = math.sqrt(0.1) * torch.randn(sims["mean"].shape, generator=torch.Generator().manual_seed(12))
    y = (sims["mean"] + noise) * model.feature_std + model.feature_mean
    with torch.no_grad():
        log_w, mu, _ = model.encode_mixture(y)
    post_mean = (log_w.exp()[..., None] * mu).sum(1)[:, 0]
    prior_mean = float((PRIOR[0].exp() * PRIOR[1][:, 0]).sum())
    z = sims["z"][:, 0]
    assert float((post_mean - z).abs().mean()) < 0.4 * float((prior_mean - z).abs().mean())


def test_bad_settings_are_refused(highway, highway_data):
    for bad in ({"simulations": 0}, {"epochs": 0}, {"lr": 0.0}, {"lr_final": 1.0, "lr": 0.1}, {"val_share": 1.0}):
        with pytest.raises(ValueError):
            SleepPhaseConfig(**bad)
    model = eb_model(highway, highway_data)
    with pytest.raises(ValueError, match="too few"):
        train_encoder(model, highway_data, SleepPhaseConfig(simulations=1, epochs=1))


def test_cli_writes_a_loadable_model(highway, highway_data, tmp_path, capsys):
    model = eb_model(highway, highway_data)
    save_model(model, tmp_path / "prior.pt")
    data = highway_data.save(tmp_path / "hw.npz")
    main(["--model", str(tmp_path / "prior.pt"), "--dataset", str(data), "--out", str(tmp_path / "sleep"),
          "--simulations", "300", "--epochs", "2", "--posterior-components", "2", "--quiet"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    loaded = load_model(out["model"])
    assert loaded.config.posterior_components == 2 and loaded.config.latent_prior == "mixture"
    torch.testing.assert_close(loaded.prior_means, model.prior_means)
    record = json.loads((tmp_path / "sleep" / "record.json").read_text())
    assert record["converged"] <= 300 and len(record["history"]) == 2
