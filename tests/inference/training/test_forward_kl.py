"""The encoder fitted by the forward KL to a fixed model: sleep and wake phases (``inference/forward_kl.py``)."""
import json
import math

import pytest
import torch
from bayes_inverse.inference.checkpoints import load_model, save_model
from bayes_inverse.inference.refinement import log_likelihood
from bayes_inverse.inference.training import forward_kl
from bayes_inverse.inference.training.forward_kl import (
    ForwardKLConfig,
    _noisy_windows,
    main,
    posterior_log_density,
    simulate,
    train_encoder,
    wake_targets,
    with_posterior_components,
)


def test_simulations_are_the_models_predictions_whatever_the_batch(highway, highway_data, eb_model):
    model = eb_model()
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


def test_the_sleep_noise_is_the_observation_models(highway, highway_data, eb_model):
    """In the encoder's z-scored units the simulated windows are the prediction plus N(0, variance)."""
    model = eb_model()
    mean = torch.randn(400, highway.window, highway.feature_dim)
    noise = model.normalize(_noisy_windows(model, mean, torch.Generator().manual_seed(0))) - mean
    assert abs(float(noise.mean())) < 0.01
    assert abs(float(noise.std()) - math.sqrt(model.config.likelihood_variance)) < 0.01


def test_wake_targets_give_failed_solves_no_weight_and_drop_windows_without_one(highway, highway_data, monkeypatch, eb_model):
    model = eb_model()
    real = forward_kl.log_likelihood

    def failing(*args, **kwargs):
        ll = real(*args, **kwargs)
        ll[0] = -math.inf  # no candidate of window 0 converged
        ll[1, :3] = -math.inf  # three of window 1's did not
        return ll

    monkeypatch.setattr(forward_kl, "log_likelihood", failing)
    tg = wake_targets(model, highway_data, 4, 10, torch.Generator().manual_seed(0))
    assert tg["ok"].tolist() == [False, True, True, True]
    assert (tg["w"][0] == 0).all() and (tg["w"][1, :3] == 0).all()
    torch.testing.assert_close(tg["w"][1:].sum(-1), torch.ones(3))
    assert math.isnan(float(tg["ess"][0])) and (tg["ess"][1:] >= 1).all()
    assert tg["converged"][0].sum() == 0 and tg["converged"][1].sum() == 7


def test_the_loss_density_is_the_encoders_mixture(highway, highway_data, eb_model):
    model = eb_model(2)
    y = torch.as_tensor(highway_data.windows[:6], dtype=torch.float32)
    z = torch.randn(6, 3, 1)
    log_w, mu, std = model.encode_mixture(y)
    w, m, s = log_w.exp()[:, None], mu[:, None, :, 0], std[:, None, :, 0]
    dens = (w * torch.exp(-0.5 * ((z - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))).sum(-1)
    torch.testing.assert_close(posterior_log_density(model, y, z), torch.log(dens))


def test_wake_targets_are_the_likelihood_weighted_prior_draws(highway, highway_data, eb_model):
    model = eb_model()
    tg = wake_targets(model, highway_data, 5, 30, torch.Generator().manual_seed(2), solve_batch=17)
    assert tg["ok"].all() and tg["z"].shape == (5, 30, 1) and len(set(tg["rows"].tolist())) == 5
    g = torch.Generator().manual_seed(2)
    rows = torch.randperm(len(highway_data), generator=g)[:5]
    torch.testing.assert_close(tg["rows"], rows, rtol=0, atol=0)
    torch.testing.assert_close(tg["z"], model.draw_prior_latents(g, 5, 30).float(), rtol=0, atol=0)
    known = highway.known_parameters(torch.as_tensor(highway_data.theta[rows.numpy()], dtype=torch.float64))
    ll = log_likelihood(model, model.decode(tg["z"]).double(), torch.as_tensor(highway_data.windows[rows.numpy()]),
                        torch.as_tensor(highway_data.before[rows.numpy()]), known)
    torch.testing.assert_close(tg["w"], torch.softmax(ll, -1).float())
    torch.testing.assert_close(tg["w"].sum(-1), torch.ones(5))
    assert ((tg["ess"] >= 1) & (tg["ess"] <= 30)).all()


def test_sleep_phase_recovers_the_latents_and_keeps_the_generative_model(highway, highway_data, eb_model):
    model = with_posterior_components(eb_model(), 2)
    assert model.config.posterior_components == 2
    kept = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("encoder.")}
    enc0 = [p.detach().clone() for p in model.encoder.parameters()]
    cfg = ForwardKLConfig(objective="sleep", simulations=3000, epochs=15, batch_size=256, lr=3e-3)
    record = train_encoder(model, highway_data, cfg, torch.Generator().manual_seed(0))
    assert record["sleep"]["converged"] == 3000 and len(record["history"]) == 15
    assert record["history"][-1]["sleep_val"] < record["history"][0]["sleep_val"] - 0.3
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
    prior_mean = float((model.prior_log_weights.exp() * model.prior_means[:, 0]).sum())
    z = sims["z"][:, 0]
    assert float((post_mean - z).abs().mean()) < 0.4 * float((prior_mean - z).abs().mean())


def test_the_wake_phase_fits_the_importance_sampled_posteriors(highway, highway_data, eb_model):
    """On held-out windows, q trained by the wake phase matches the importance-sampled posterior
    mean of those windows far better than the prior does."""
    model = with_posterior_components(eb_model(), 2)
    train, held_out = highway_data.split()
    cfg = ForwardKLConfig(objective="wake", wake_windows=len(train), candidates=40, epochs=20, batch_size=32, lr=3e-3)
    record = train_encoder(model, train, cfg, torch.Generator().manual_seed(0))
    first, last = record["history"][0], record["history"][-1]
    assert "sleep" not in record and "sleep_val" not in last
    assert last["wake_val"] < first["wake_val"] - 0.3
    assert record["wake"]["windows_used"] == len(train) and 1 <= record["wake"]["median_effective_sample_size"] <= 40
    tg = wake_targets(model, held_out, len(held_out), 60, torch.Generator().manual_seed(9))
    is_mean = (tg["w"][..., None] * tg["z"]).sum(1)[:, 0]
    y = torch.as_tensor(held_out.windows[tg["rows"].numpy()], dtype=torch.float32)
    with torch.no_grad():
        log_w, mu, _ = model.encode_mixture(y)
    q_mean = (log_w.exp()[..., None] * mu).sum(1)[:, 0]
    prior_mean = float((model.prior_log_weights.exp() * model.prior_means[:, 0]).sum())
    assert float((q_mean - is_mean).abs().mean()) < 0.4 * float((prior_mean - is_mean).abs().mean())


def test_bad_settings_are_refused(highway, highway_data, eb_model):
    for bad in ({"simulations": 0}, {"candidates": 0}, {"epochs": 0}, {"lr": 0.0}, {"lr_final": 1.0, "lr": 0.1},
                {"val_share": 1.0}, {"objective": "dream"}):
        with pytest.raises(ValueError):
            ForwardKLConfig(**bad)
    model = eb_model()
    with pytest.raises(ValueError, match="too few"):
        train_encoder(model, highway_data, ForwardKLConfig(objective="sleep", simulations=1, epochs=1))
    with pytest.raises(ValueError, match="too few"):
        train_encoder(model, highway_data, ForwardKLConfig(objective="wake", wake_windows=1, candidates=2, epochs=1))


def test_cli_writes_a_loadable_model(highway, highway_data, tmp_path, capsys, eb_model):
    model = eb_model()
    save_model(model, tmp_path / "prior.pt")
    data = highway_data.save(tmp_path / "hw.npz")
    main(["--model", str(tmp_path / "prior.pt"), "--dataset", str(data), "--out", str(tmp_path / "sleep"),
          "--objective", "both", "--simulations", "300", "--wake-windows", "40", "--candidates", "8", "--epochs", "2",
          "--posterior-components", "2", "--quiet"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    loaded = load_model(out["model"])
    assert loaded.config.posterior_components == 2 and loaded.config.latent_prior == "mixture"
    torch.testing.assert_close(loaded.prior_means, model.prior_means)
    record = json.loads((tmp_path / "sleep" / "record.json").read_text())
    assert record["sleep"]["simulations"] == 300 and record["wake"]["windows"] == 40 and len(record["history"]) == 2
    assert all(math.isfinite(v) for row in record["history"] for v in row.values())


def test_both_objectives_with_fewer_wake_windows_than_batches(highway, highway_data, eb_model):
    """``both`` trains the two losses; the smaller objective's empty batches are skipped (finite losses)."""
    model = eb_model()
    cfg = ForwardKLConfig(objective="both", simulations=600, wake_windows=60, candidates=4, epochs=3, batch_size=16,
                          lr=3e-3)
    rows = []
    record = train_encoder(model, highway_data, cfg, torch.Generator().manual_seed(0), on_epoch=rows.append)
    assert rows == record["history"]
    assert all(math.isfinite(v) for row in record["history"] for v in row.values())
    first, last = record["history"][0], record["history"][-1]
    assert last["sleep_val"] < first["sleep_val"] and last["wake_val"] < first["wake_val"]


def test_held_out_episodes_are_whole():
    episode = torch.tensor([0] * 5 + [1] * 3 + [2] * 6 + [3] * 4)
    val = forward_kl._held_out_episodes(episode, 0.3, torch.Generator().manual_seed(0))
    for e in range(4):
        assert val[episode == e].all() or not val[episode == e].any()
    assert 0 < int(val.sum()) < len(episode)
