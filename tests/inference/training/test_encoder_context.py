"""An encoder that also sees each window's start state and known parameters (``VAEConfig.encoder_context``)."""
import dataclasses

import pytest
import torch
from bayes_inverse.inference.belief import Belief
from bayes_inverse.inference.checkpoints import load_model, load_pretrained, save_model
from bayes_inverse.inference.training.forward_kl import (
    ForwardKLConfig,
    _noisy_windows,
    posterior_log_density,
    simulate,
    train_encoder,
    with_encoder,
)
from bayes_inverse.inference.vae import StructuredVAE


def context_of(highway, data, rows):
    return (torch.as_tensor(data.before[rows]), highway.known_parameters(torch.as_tensor(data.theta[rows])))


def test_the_context_is_the_start_state_and_the_known_parameters_normalized(highway, highway_data, eb_model):
    model = with_encoder(eb_model(2), context=True, data=highway_data)
    n = highway.state_dim
    assert model.known_indices == [0]  # the robot's reference speed; the human's desired speed is hidden
    assert model.context_dim == n + 1
    before, known = context_of(highway, highway_data, slice(None))
    raw = torch.cat([before, known[:, :1]], -1)
    torch.testing.assert_close(model.context_mean, raw.mean(0).float())
    std = raw.std(0)
    torch.testing.assert_close(model.context_std, torch.where(std > 1e-6, std, torch.ones_like(std)).float())
    # the encoder's input layer takes the window and the context
    assert model.encoder[0].in_features == highway.window * highway.feature_dim + n + 1


def test_the_encoder_reads_the_context_and_refuses_to_go_without_it(highway, highway_data, eb_model):
    model = with_encoder(eb_model(2), context=True, data=highway_data)
    y = torch.as_tensor(highway_data.windows[:4], dtype=torch.float32)
    before, known = context_of(highway, highway_data, slice(0, 4))
    with pytest.raises(ValueError, match="encoder_context"):
        model.encode_mixture(y)
    with pytest.raises(ValueError, match="encoder_context"):
        Belief(model, 10).posterior_samples(y)
    with pytest.raises(ValueError, match="one row per window"):
        model.encode_mixture(y, before[:3], known[:3])
    with pytest.raises(ValueError, match="before"):
        model.encode_mixture(y, before[:, :2], known)
    with torch.no_grad():
        _, mu, _ = model.encode_mixture(y, before, known)
        moved = before.clone()
        moved[:, 0] += 5.0  # the robot 5 m further ahead: another gap
        _, mu2, _ = model.encode_mixture(y, moved, known)
    assert not torch.allclose(mu, mu2)
    # a window-only encoder ignores a context it is given
    plain = eb_model(2)
    with torch.no_grad():
        a, b = plain.encode_mixture(y), plain.encode_mixture(y, moved, known)
    for s, t in zip(a, b):
        torch.testing.assert_close(s, t, rtol=0, atol=0)


def test_a_window_alone_equals_its_row_in_a_batch(highway, highway_data, eb_model):
    model = with_encoder(eb_model(2), context=True, data=highway_data)
    y = torch.as_tensor(highway_data.windows[:9], dtype=torch.float32)
    before, known = context_of(highway, highway_data, slice(0, 9))
    with torch.no_grad():
        batch = model.encode_mixture(y, before, known)
        alone = model.encode_mixture(y[4:5], before[4:5], known[4:5])
    for s, t in zip(batch, alone):
        torch.testing.assert_close(s[4:5], t, rtol=0, atol=1e-6)


def test_save_and_load_keep_the_context(highway, highway_data, tmp_path, eb_model):
    model = with_encoder(eb_model(2), context=True, data=highway_data)
    save_model(model, tmp_path / "m.pt")
    loaded = load_model(tmp_path / "m.pt")
    assert loaded.config.encoder_context is True
    torch.testing.assert_close(loaded.context_std, model.context_std, rtol=0, atol=0)
    y = torch.as_tensor(highway_data.windows[:5], dtype=torch.float32)
    ctx = context_of(highway, highway_data, slice(0, 5))
    with torch.no_grad():
        for s, t in zip(model.encode_mixture(y, *ctx), loaded.encode_mixture(y, *ctx)):
            torch.testing.assert_close(s, t, rtol=0, atol=0)
    # files from before the option read as window-only encoders
    old = load_pretrained("highway_eb")
    assert old.config.encoder_context is False and not hasattr(old, "context_mean")
    with pytest.raises(ValueError, match="True or False"):
        StructuredVAE(highway, dataclasses.replace(model.config, encoder_context="yes"))


def test_a_new_context_encoder_needs_data(highway, highway_data, eb_model):
    with pytest.raises(ValueError, match="needs data"):
        with_encoder(eb_model(2), context=True)
    # another number of components keeps a context model's normalization
    ctx = with_encoder(eb_model(2), context=True, data=highway_data)
    three = with_encoder(ctx, 3)
    assert three.config.encoder_context and three.config.posterior_components == 3
    torch.testing.assert_close(three.context_mean, ctx.context_mean, rtol=0, atol=0)
    with pytest.raises(ValueError, match="no context"):
        eb_model(2).set_context_statistics(*context_of(highway, highway_data, slice(0, 3)))


def test_on_the_highway_the_start_state_makes_a_better_posterior(highway, highway_data, eb_model):
    """The highway observes speeds, not positions: the gap behind the robot (whether the human is
    blocked) is in the start state only. Fitted by the sleep phase to the same model, the
    encoder that sees it has the lower held-out loss (the forward KL up to a constant)."""
    cfg = ForwardKLConfig(objective="sleep", simulations=4000, epochs=25, batch_size=256, lr=3e-3)
    # fresh draws of the model's joint, the same for both encoders
    sims = simulate(eb_model(2), highway_data, 3000, torch.Generator().manual_seed(5))
    assert sims["converged"].all()
    y = _noisy_windows(eb_model(2), sims["mean"], torch.Generator().manual_seed(6))
    ctx = context_of(highway, highway_data, sims["rows"].numpy())
    loss = {}
    for context in (False, True):
        model = with_encoder(eb_model(2), context=context, data=highway_data)
        train_encoder(model, highway_data, cfg, torch.Generator().manual_seed(0))
        with torch.no_grad():
            loss[context] = -posterior_log_density(model, y, sims["z"][:, None], *ctx)[:, 0]
    gain = loss[False] - loss[True]
    assert float(gain.mean()) > 4 * float(gain.std()) / len(gain) ** 0.5, (float(gain.mean()), float(gain.std()))
