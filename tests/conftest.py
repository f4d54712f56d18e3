import numpy as np
import pytest
import torch
from bayes_inverse.envs.scenarios import IntersectionScenario

SCENARIO = IntersectionScenario()


@pytest.fixture(scope="session")
def intersection_game():
    return SCENARIO.game


def intersection_instances(batch: int, seed: int = 0):
    """Initial states and parameters ``(x0 (B, 8), theta (B, 4))`` from the reference distributions."""
    rng = np.random.default_rng(seed)
    x0 = torch.as_tensor(SCENARIO.sample_initial_states(rng, batch))
    theta, _ = SCENARIO.sample_parameters(rng, batch)
    return x0, torch.as_tensor(theta)


@pytest.fixture(scope="session")
def instances():
    return intersection_instances


@pytest.fixture(scope="session")
def mid_episode(intersection_game):
    """Closed-loop states 20 and 40 steps into 8 episodes (receding horizon, warm-started)."""
    from bayes_inverse.solver import shift_warm_start, solve

    x, theta = intersection_instances(8, seed=3)
    warm, keep = None, []
    for t in range(41):
        if t in (20, 40):
            keep.append((x.clone(), theta.clone()))
        sol = solve(intersection_game, x, theta, warm_start=warm)
        x, warm = sol.states[:, 1], shift_warm_start(intersection_game, sol)
    return torch.cat([k[0] for k in keep]), torch.cat([k[1] for k in keep])
