"""``VAEConfig.preactivation_bound``: the decoder's pre-``tanh`` outputs beyond a bound cost
``sum relu(|a| - bound)^2`` per sample, which gives a saturated decoder back the gradient that
``tanh`` no longer passes."""
import dataclasses

import numpy as np
import pytest
import torch
from bayes_inverse.inference import load_model, save_model
from bayes_inverse.inference.training.train import TrainConfig, train
from bayes_inverse.inference.vae import StructuredVAE


def _saturate(model, offset: float):
    """Decoder output = ``offset`` for every latent (the last layer's weights zeroed)."""
    with torch.no_grad():
        model.decoder[-1].weight.zero_()
        model.decoder[-1].bias.fill_(offset)


def test_penalty_is_the_excess_squared_and_off_by_default(highway_vae):
    a = torch.tensor([[0.5, -1.9], [2.5, -3.0], [-2.0, 2.0]])
    assert highway_vae.config.preactivation_bound == 0 and (highway_vae.saturation_penalty(a) == 0).all()
    bounded = StructuredVAE(highway_vae.scenario, dataclasses.replace(highway_vae.config, preactivation_bound=2.0))
    torch.testing.assert_close(bounded.saturation_penalty(a), torch.tensor([0.0, 0.25 + 1.0, 0.0]))
    z = torch.randn(5, 1)
    torch.testing.assert_close(highway_vae.decode(z), highway_vae.squash(highway_vae.decoder(z)), atol=0, rtol=0)


def test_the_bound_adds_its_penalty_to_the_loss_and_unsaturates_the_gradient(highway, highway_vae, highway_data, batch):
    w, before, theta = batch(highway_data, np.arange(0, 120, 30))
    bounded = StructuredVAE(highway, dataclasses.replace(highway_vae.config, preactivation_bound=2.0),
                            highway_vae.feature_mean, highway_vae.feature_std)
    bounded.load_state_dict(highway_vae.state_dict())
    for m in (highway_vae, bounded):
        _saturate(m, 4.0)  # tanh(4) = 0.9993: decoded speeds at the box's top, 19.99 of 20
    eps = torch.randn(len(w), 1, generator=torch.Generator().manual_seed(0))
    plain, pen = highway_vae.elbo(w, before, theta, eps=eps), bounded.elbo(w, before, theta, eps=eps)
    assert plain.converged.all() and pen.converged.all()
    torch.testing.assert_close(pen.loss, plain.loss + (4.0 - 2.0) ** 2)  # every sample pays (4 - 2)^2
    grads = []
    for m, t in ((highway_vae, plain), (bounded, pen)):
        m.zero_grad()
        t.loss.backward()
        grads.append(float(m.decoder[-1].bias.grad))
    # the penalty's gradient 2 (4 - 2) = 4 pulls the output back inside; the saturated tanh passes almost nothing
    assert abs(grads[0]) < 0.05 and grads[1] > 3.9


def test_bound_round_trips_and_trains(tmp_path, highway_vae, highway_data):
    bounded = StructuredVAE(highway_vae.scenario, dataclasses.replace(highway_vae.config, preactivation_bound=1.5),
                            highway_vae.feature_mean, highway_vae.feature_std)
    assert load_model(save_model(bounded, tmp_path / "m.pt")).config.preactivation_bound == 1.5
    path = highway_data.save(tmp_path / "h.npz")
    out = train(TrainConfig(str(path), epochs=1, batch_size=64, val_windows=64, vae={"preactivation_bound": 1.5}), tmp_path / "run",
                progress=False)
    assert load_model(out["model_path"]).config.preactivation_bound == 1.5
    with pytest.raises(SystemExit):
        from bayes_inverse.inference.training.train import main

        main(["--dataset", str(path), "--preactivation-bound", "-1"])
