import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import generate_dataset
from bayes_inverse.inference.training.train import feature_statistics
from bayes_inverse.inference.vae import StructuredVAE, VAEConfig


@pytest.fixture(scope="session")
def highway():
    return make_scenario("highway")


@pytest.fixture(scope="session")
def highway_data(highway):
    data, _ = generate_dataset(highway, episodes=12, train_episodes=10, seed=0, progress=False)
    return data


@pytest.fixture()
def highway_vae(highway, highway_data):
    torch.manual_seed(0)
    mean, std = feature_statistics(highway_data.windows)
    return StructuredVAE(highway, VAEConfig(latent_dim=1), mean, std)


@pytest.fixture(scope="session")
def batch():
    """``batch(data, idx)``: windows, states before them and the robot's knowledge of theta."""

    def make(data, idx):
        sc = make_scenario(data.config["scenario"])
        theta = sc.known_parameters(torch.as_tensor(data.theta[idx]))
        return torch.as_tensor(data.windows[idx], dtype=torch.float32), torch.as_tensor(data.before[idx]), theta

    return make


@pytest.fixture(scope="session")
def eb_model(highway, highway_data):
    """``eb_model(k=1)``: a fresh highway model of the empirical-Bayes kind (identity decoder,
    the two-component mixture prior weights 0.4 / 0.6, means -0.8 / 0.9, stds 0.25 / 0.3 in the
    latent, variance 0.1) with a ``k``-component encoder."""

    def make(k=1):
        torch.manual_seed(0)
        cfg = VAEConfig(latent_dim=1, decoder="identity", latent_prior="mixture", prior_components=2,
                        posterior_components=k, likelihood_variance=0.1)
        model = StructuredVAE(highway, cfg, *feature_statistics(highway_data.windows))
        model.set_latent_prior(torch.log(torch.tensor([0.4, 0.6])), torch.tensor([[-0.8], [0.9]]),
                               torch.tensor([[0.25], [0.3]]))
        return model

    return make


@pytest.fixture(scope="session")
def eb_prior():
    """The mixture prior of ``eb_vae``: log weights, means and stds in the latent."""
    return torch.log(torch.tensor([0.3, 0.7])), torch.tensor([[-0.8], [0.9]]), torch.tensor([[0.2], [0.3]])


@pytest.fixture()
def eb_vae(highway, highway_data, eb_prior):
    """A highway VAE with the identity decoder and a two-component mixture prior (``eb_prior``)."""
    torch.manual_seed(0)
    cfg = VAEConfig(latent_dim=1, decoder="identity", latent_prior="mixture", prior_components=2)
    model = StructuredVAE(highway, cfg, *feature_statistics(highway_data.windows))
    model.set_latent_prior(*eb_prior)
    return model


@pytest.fixture(scope="session")
def prediction_windows():
    """``prediction_windows(scenario, batch, seed)``: noise-free windows ``(B, W, F)`` of the
    scenario's game solved at true parameters drawn from its prior, with their initial states
    ``(B, n)`` and parameters ``(B, p)`` (the MLE's exact minimizer is the truth)."""
    import numpy as np
    from bayes_inverse.solver import solve

    def make(sc, batch, seed):
        rng = np.random.default_rng(seed)
        x0 = torch.as_tensor(sc.sample_initial_states(rng, batch))
        theta = torch.as_tensor(sc.sample_parameters(rng, batch)[0])
        sol = solve(sc.game, x0, theta)
        assert sol.converged.all()
        return sc.observe(sol.states[:, 1:sc.window + 1]).detach(), x0, theta

    return make
