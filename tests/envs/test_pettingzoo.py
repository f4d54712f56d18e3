import importlib
import warnings

import numpy as np
import pytest
from bayes_inverse.envs import highway_v0, intersection4_v0
from bayes_inverse.envs.scenarios import SCENARIOS
from pettingzoo.test import parallel_api_test


@pytest.mark.parametrize("name", sorted(n for n in SCENARIOS if n != "intersection4"))  # 4 players: below
@pytest.mark.parametrize("external_humans", [False, True])
def test_parallel_api(name, external_humans):
    module = importlib.import_module(f"bayes_inverse.envs.{name}_v{SCENARIOS[name].version}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the API test passes unknown reset options on purpose
        parallel_api_test(module.parallel_env(external_humans=external_humans), num_cycles=12)


def test_agents_and_versioned_names():
    env = intersection4_v0.parallel_env()
    assert env.possible_agents == ["robot"] and env.metadata["name"] == "intersection4_v0"
    env = intersection4_v0.parallel_env(external_humans=True)
    assert env.possible_agents == ["robot", "human_n", "human_w", "human_e"]
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(env.possible_agents)


def _episode(seed, steps=None, external_humans=False):
    env = highway_v0.parallel_env(external_humans=external_humans)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    frames = [obs]
    rewards = []
    k = 0
    while env.agents and (steps is None or k < steps):
        actions = {a: rng.uniform(-2, 2, env.action_space(a).shape).astype(np.float32) for a in env.agents}
        obs, rew, term, trunc, info = env.step(actions)
        frames.append(obs)
        rewards.append(rew)
        k += 1
    return frames, rewards


def test_multi_step_seeded_determinism_over_a_full_episode():
    a_obs, a_rew = _episode(4)
    b_obs, b_rew = _episode(4)
    assert len(a_obs) == 41  # 40 steps, then the agents are done
    for x, y in zip(a_obs[1:], b_obs[1:]):
        for agent in x:
            np.testing.assert_array_equal(x[agent], y[agent])
    assert a_rew == b_rew
    c_obs, _ = _episode(5, steps=3)
    assert np.abs(c_obs[3]["robot"] - a_obs[3]["robot"]).max() > 1e-3


def test_external_humans_receive_their_own_rewards():
    _, rewards = _episode(1, steps=3, external_humans=True)
    assert set(rewards[0]) == {"robot", "human"} and rewards[0]["robot"] != rewards[0]["human"]


def test_pettingzoo_registry():
    import pettingzoo

    import bayes_inverse  # noqa: F401

    env = pettingzoo.make("parallel", "bayes_inverse/intersection4-v0", external_humans=True)
    assert env.possible_agents == ["robot", "human_n", "human_w", "human_e"]
    aec = pettingzoo.make("aec", "bayes_inverse/highway-v0")
    aec.reset(seed=0)
    assert aec.agents == ["robot"]
