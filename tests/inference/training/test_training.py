import dataclasses

import pytest
import torch
from bayes_inverse.envs.datasets import generate_dataset
from bayes_inverse.envs.scenarios.highway import HighwayConfig, HighwayScenario
from bayes_inverse.inference import load_model
from bayes_inverse.inference.belief import Belief
from bayes_inverse.inference.training.train import TrainConfig, train


def test_short_training_lowers_the_loss_and_resumes(tmp_path, highway_data):
    path = highway_data.save(tmp_path / "h.npz")
    cfg = TrainConfig(str(path), epochs=2, batch_size=64, lr=3e-3, val_windows=128)
    out = train(cfg, tmp_path / "run", progress=False)
    h = out["history"]
    assert h[-1]["val_loss"] < h[0]["val_loss"] and h[-1]["train_loss"] < h[0]["train_loss"]
    for f in ("checkpoint.pt", "config.json", "history.json", "loss.png", "model.pt", "model.json"):
        assert (tmp_path / "run" / f).exists(), f
    resumed = train(dataclasses.replace(cfg, epochs=3), tmp_path / "run", resume=tmp_path / "run" / "checkpoint.pt", progress=False)
    assert [e["epoch"] for e in resumed["history"]] == [1, 2, 3]
    assert resumed["history"][:2] == h


def test_learned_prior_recovers_a_known_unimodal_prior(tmp_path):
    """A highway whose humans all want about 7 m/s (one mode, spread 1 m/s, away from the box's
    middle at 10, where an untrained decoder puts its prior): the learned prior's mean and
    spread are the training episodes' own within three standard errors (of a mean,
    ``sigma / sqrt(n)``, and of a spread, ``sigma / sqrt(2 n)``, over ``n`` episodes)."""
    import numpy as np

    sc = HighwayScenario(HighwayConfig(slow_mode=0.35, fast_mode=0.35, mode_std=1.0))
    data, _ = generate_dataset(sc, episodes=60, train_episodes=50, seed=1, progress=False)
    path = data.save(tmp_path / "toy.npz")
    out = train(TrainConfig(str(path), epochs=8, batch_size=128, lr=3e-3, val_windows=256), tmp_path / "run",
                progress=False, scenario=sc)
    model = load_model(out["model_path"], sc)
    prior = Belief(model).prior_samples(5000, torch.Generator().manual_seed(0))[:, 0].double()
    tr, _ = data.split()
    truth = tr.theta[np.unique(tr.episode, return_index=True)[1]][:, sc.hidden_indices].reshape(-1)
    n, sigma = len(truth), truth.std()
    assert abs(prior.mean().item() - truth.mean()) < 3 * sigma / np.sqrt(n), (prior.mean(), truth.mean())
    assert abs(prior.std().item() - sigma) < 3 * sigma / np.sqrt(2 * n), (prior.std(), sigma)
    with pytest.raises(ValueError, match="different configuration"):  # the default highway is another scenario
        train(TrainConfig(str(path), epochs=1), tmp_path / "bad", progress=False)


def test_init_starts_from_a_trained_models_weights(tmp_path, highway_data):
    """``TrainConfig.init``: the run starts at the given model's weights (a tiny learning rate
    leaves them there), and a model of other network sizes is refused."""
    path = highway_data.save(tmp_path / "hw.npz")
    first = train(TrainConfig(str(path), epochs=1, batch_size=64, val_windows=16), tmp_path / "a", progress=False)
    cfg = TrainConfig(str(path), epochs=1, batch_size=64, val_windows=16, lr=1e-12, lr_final=1e-12, seed=5,
                      init=first["model_path"])
    second = train(cfg, tmp_path / "b", progress=False)
    a, b = load_model(first["model_path"]), load_model(second["model_path"])
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        torch.testing.assert_close(x, y, atol=1e-8, rtol=0, msg=name)
    with pytest.raises(ValueError, match=r"init model .* has latent_dim=1, this run 2"):
        train(dataclasses.replace(cfg, vae={"latent_dim": 2}), tmp_path / "c", progress=False)


def test_freeze_decoder_trains_the_encoder_only(tmp_path, highway_data):
    path = highway_data.save(tmp_path / "hw.npz")
    first = train(TrainConfig(str(path), epochs=1, batch_size=64, val_windows=16), tmp_path / "a", progress=False)
    second = train(TrainConfig(str(path), epochs=1, batch_size=64, val_windows=16, lr=3e-3, init=first["model_path"],
                               freeze_decoder=True), tmp_path / "b", progress=False)
    a, b = load_model(first["model_path"]), load_model(second["model_path"])
    for x, y in zip(a.decoder.parameters(), b.decoder.parameters()):
        torch.testing.assert_close(x, y, atol=0, rtol=0)
    assert any((x - y).abs().max() > 1e-4 for x, y in zip(a.encoder.parameters(), b.encoder.parameters()))
