import numpy as np
import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.inference import load_model, save_model
from bayes_inverse.inference.belief import Belief, kmeans

from bayes_inverse import seeding


def test_elbo_gradients_reach_encoder_and_decoder_through_the_solver(highway_vae, highway_data, batch):
    w, before, theta = batch(highway_data, np.arange(0, 300, 20))
    eps = torch.randn(len(w), 1, generator=torch.Generator().manual_seed(0))
    terms = highway_vae.elbo(w, before, theta, eps=eps)
    assert terms.converged.all()
    terms.loss.backward()
    for name, p in highway_vae.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    # the decoder's gradient is the one of the loss through the game: check it by finite differences
    W = highway_vae.decoder[-1].bias
    g = W.grad.clone()
    with torch.no_grad():
        h = 1e-3
        W += h
        up = highway_vae.elbo(w, before, theta, eps=eps).loss.item()
        W -= 2 * h
        down = highway_vae.elbo(w, before, theta, eps=eps).loss.item()
        W += h
    assert abs((up - down) / (2 * h) - g.item()) < 1e-2 * max(1.0, abs(g.item()))


def test_kl_is_the_gaussian_kl(highway_vae, highway_data, batch):
    w, before, theta = batch(highway_data, np.arange(5))
    mu, std = highway_vae.encode(w)
    terms = highway_vae.elbo(w, before, theta, eps=torch.zeros_like(mu))
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(mu, std), torch.distributions.Normal(0.0, 1.0)).sum(-1)
    torch.testing.assert_close(terms.kl, ref.detach())


def test_decoded_parameters_stay_in_the_box(highway_vae, highway):
    z = 100 * torch.randn(1000, 1)
    theta = highway_vae.decode(z)
    assert (theta >= torch.as_tensor(highway.hidden_low, dtype=torch.float32)).all()
    assert (theta <= torch.as_tensor(highway.hidden_high, dtype=torch.float32)).all()


def test_posterior_sampling_is_deterministic_under_a_seed(highway_vae, highway_data):
    b = Belief(highway_vae, num_samples=100)
    w = torch.as_tensor(highway_data.windows[:4])
    a = b.posterior_samples(w, generator=torch.Generator().manual_seed(3))
    c = b.posterior_samples(w, generator=torch.Generator().manual_seed(3))
    d = b.posterior_samples(w, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(a, c, atol=0, rtol=0)
    assert a.shape == (4, 100, 1) and (a - d).abs().max() > 0
    # too few observations: the prior's latents from the same standard-normal draws (a normal
    # prior's latents are the draws themselves), the full windows' samples unchanged
    short = b.posterior_samples(w, generator=torch.Generator().manual_seed(3), valid=torch.tensor([15, 3, 15, 0]))
    eps = seeding.randn(torch.Generator().manual_seed(3), 4, 100, 1)
    torch.testing.assert_close(short[[1, 3]], highway_vae.decode(eps[[1, 3]]), atol=0, rtol=0)
    torch.testing.assert_close(short[[0, 2]], a[[0, 2]], atol=0, rtol=0)
    assert (short[1] - a[1]).abs().max() > 0  # the window's posterior is not the prior
    # counts as the Gymnasium env's observation gives them (0-d float arrays) work the same
    as_arrays = b.posterior_samples(w, generator=torch.Generator().manual_seed(3),
                                    valid=[np.array(15.0), np.array(3.0), np.array(15.0), np.array(0.0)])
    torch.testing.assert_close(as_arrays, short, atol=0, rtol=0)
    with pytest.raises(ValueError, match="one count per window"):
        b.posterior_samples(w, valid=[15, 15])


def test_kmeans_finds_two_separated_clusters():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(3, 300, 2, generator=g) * 0.05 + torch.tensor([1.0, 0.0])
    b = torch.randn(3, 100, 2, generator=g) * 0.05 - torch.tensor([1.0, 0.0])
    cl = kmeans(torch.cat((a, b), 1), 2, generator=g)
    heavy = cl.heaviest()
    torch.testing.assert_close(heavy, torch.tensor([[1.0, 0.0]] * 3), atol=0.02, rtol=0)
    torch.testing.assert_close(cl.weights.sort(-1).values, torch.tensor([[0.25, 0.75]] * 3))


def test_checkpoint_round_trip_and_scenario_check(tmp_path, highway_vae, highway_data):
    path = save_model(highway_vae, tmp_path / "m.pt")
    back = load_model(path)
    w = torch.as_tensor(highway_data.windows[:3])
    torch.testing.assert_close(back.encode(w)[0], highway_vae.encode(w)[0])
    assert (tmp_path / "m.json").exists()
    with pytest.raises(ValueError, match="different configuration"):
        load_model(path, make_scenario("intersection"))
