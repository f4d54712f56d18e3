"""KL annealing (``TrainConfig.kl_warmup_epochs``): the KL term's weight in the training loss
rises linearly from 0 to ``kl_weight``; the reported KL and the validation loss stay unscaled."""
import numpy as np
import pytest
import torch
from bayes_inverse.inference.train import TrainConfig, kl_scale, train


def test_scale_rises_linearly_then_stays():
    cfg = TrainConfig("unused.npz", kl_warmup_epochs=2)
    assert [kl_scale(cfg, s, 10) for s in (0, 5, 10, 20, 35)] == [0.0, 0.25, 0.5, 1.0, 1.0]
    assert kl_scale(TrainConfig("unused.npz"), 0, 10) == 1.0  # no annealing: the paper's loss from the start
    with pytest.raises(ValueError, match="kl_warmup_epochs must be >= 0"):
        TrainConfig("unused.npz", kl_warmup_epochs=-1)


@pytest.mark.parametrize("components", [1, 2])
def test_loss_scales_the_kl_term_only(highway_vae, highway_data, batch, components):
    model = highway_vae
    if components == 2:
        from bayes_inverse.inference.vae import StructuredVAE, VAEConfig

        model = StructuredVAE(highway_vae.scenario, VAEConfig(latent_dim=1, posterior_components=2, prediction_horizon=20),
                              highway_vae.feature_mean, highway_vae.feature_std)
    w, before, theta = batch(highway_data, np.arange(0, 120, 20))
    eps = torch.randn(len(w), 1, generator=torch.Generator().manual_seed(0))
    full = model.elbo(w, before, theta, eps=eps)
    assert full.converged.all()
    for scale in (0.0, 0.3):
        t = model.elbo(w, before, theta, eps=eps, kl_scale=scale)
        torch.testing.assert_close(t.kl, full.kl)  # the reported KL is the true one
        torch.testing.assert_close(t.reconstruction, full.reconstruction)
        if components == 1:
            expected = float((full.reconstruction.double() + scale * full.kl.double()).mean())
            torch.testing.assert_close(t.loss.item(), expected)
        else:  # the mixture's loss is linear in the scale: loss(s) = loss(0) + s (loss(1) - loss(0))
            zero = model.elbo(w, before, theta, eps=eps, kl_scale=0.0).loss.item()
            torch.testing.assert_close(t.loss.item(), zero + scale * (full.loss.item() - zero), rtol=1e-6, atol=1e-6)


def test_training_with_warmup_runs_and_cli_refuses_negative(tmp_path, highway_data):
    path = highway_data.save(tmp_path / "h.npz")
    out = train(TrainConfig(str(path), epochs=1, batch_size=64, val_windows=64, kl_warmup_epochs=1.0), tmp_path / "run",
                progress=False)
    assert np.isfinite(out["history"][-1]["val_loss"])
    from bayes_inverse.inference.train import main

    with pytest.raises(SystemExit):
        main(["--dataset", str(path), "--kl-warmup-epochs", "-1"])
