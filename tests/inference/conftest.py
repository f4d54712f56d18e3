import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import generate_dataset
from bayes_inverse.inference.train import feature_statistics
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
