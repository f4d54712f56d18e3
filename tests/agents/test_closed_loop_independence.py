"""In closed loop an episode plays the same alone and in a batch: the simulated humans' solves,
the robot's solves and the agent's randomness (one stream per episode) depend on the episode only."""
import numpy as np
import pytest
import torch
from bayes_inverse.agents import make
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv
from bayes_inverse.inference.belief import kmeans

from bayes_inverse.seeding import EpisodeStreams, episode_seed


def _episodes(scenario: str, agent: str, x0, theta, modes, seeds, steps: int | None = None):
    env = BayesInverseVectorEnv(num_envs=len(x0), scenario=scenario, oracle=True)
    a = make(agent, env.scenario, seed=3)
    obs, info = env.reset(seed=0, options={"x0": x0, "theta": theta, "modes": modes})
    a.reset(obs, info, seeds=seeds)
    fallbacks = np.zeros(len(x0), dtype=int)
    for _ in range(steps or env.scenario.episode_steps):
        obs, *_rest, info = env.step(a.act(obs, info))
        fallbacks += a.last_step["fallback"]
    return env.sim.states.numpy(), fallbacks, env.sim.fallbacks.numpy()


@pytest.mark.parametrize(("scenario", "agent", "batch", "steps"), [
    ("intersection", "GT", 8, None),  # the case: every episode fell back at step 37 in a batch
    ("intersection", "B-PinE", 4, 40),
    ("highway", "R-MLE", 4, 25),
    pytest.param("intersection4", "GT", 4, None, marks=pytest.mark.slow),
])
def test_an_episode_plays_the_same_alone_and_batched(scenario, agent, batch, steps):
    env = BayesInverseVectorEnv(num_envs=1, scenario=scenario, oracle=True)
    sc = env.scenario
    rng = np.random.default_rng(1)
    modes = np.zeros(batch, dtype=np.int64)  # the hard mode of the intersection: left turns
    theta, _ = sc.sample_parameters(rng, batch)
    x0 = sc.sample_initial_states(rng, batch, theta)
    seeds = [episode_seed(7, i) for i in range(batch)]
    states, robot_fb, human_fb = _episodes(scenario, agent, x0, theta, modes, seeds, steps)
    for i in range(batch):
        s, r, h = _episodes(scenario, agent, x0[[i]], theta[[i]], modes[[i]], seeds[i : i + 1], steps)
        np.testing.assert_allclose(states[i], s[0], atol=1e-6, rtol=0)
        assert (robot_fb[i], human_fb[i]) == (r[0], h[0])


def test_episode_streams_do_not_depend_on_the_batch():
    x = torch.randn(5, 200, 2, generator=torch.Generator().manual_seed(0))
    x[:, :100] += 3.0
    seeds = [11, 12, 13, 14, 15]
    full = kmeans(x, 2, generator=EpisodeStreams(seeds))
    for i in range(5):
        one = kmeans(x[[i]], 2, generator=EpisodeStreams(seeds[i : i + 1]))
        torch.testing.assert_close(full.centers[i], one.centers[0])
    with pytest.raises(ValueError, match="5 episode streams for a batch of 4"):
        kmeans(x[:4], 2, generator=EpisodeStreams(seeds))
