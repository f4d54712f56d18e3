import warnings

import gymnasium as gym
import numpy as np
import pytest
from bayes_inverse.envs.registration import ENVIRONMENTS
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv
from gymnasium.utils.env_checker import check_env

import bayes_inverse  # noqa: F401  (registers the environments)


@pytest.mark.parametrize("env_id", sorted(ENVIRONMENTS))
def test_gymnasium_env_checker(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # infinite Box bounds are intended: positions are unbounded
        check_env(env.unwrapped, skip_render_check=env_id.endswith("Intersection4-v0"))
    env.close()


def test_module_prefixed_id_and_native_vector_env():
    env = gym.make("bayes_inverse:BayesInverse/Intersection-v0")
    assert env.unwrapped.scenario.name == "intersection"
    venv = gym.make_vec("BayesInverse/Intersection-v0", num_envs=4, vectorization_mode="vector_entry_point", oracle=True)
    assert isinstance(venv.unwrapped, BayesInverseVectorEnv)
    obs, info = venv.reset(seed=0)
    assert obs.shape == (4, env.observation_space.shape[0]) and obs.dtype == np.float64
    obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
    assert rew.shape == (4,) and term.shape == (4,) and not term.any() and not trunc.any()
    assert info["oracle"]["hidden_parameters"].shape == (4, 2) and info["_oracle"].all() and info["oracle"]["_hidden_parameters"].all()
    assert info["human_solver_converged"].all()


def test_single_env_matches_the_vector_env_for_the_same_initial_conditions():
    env = gym.make("BayesInverse/Highway-v0")
    venv = gym.make_vec("BayesInverse/Highway-v0", num_envs=2, vectorization_mode="vector_entry_point", oracle=True)
    obs_v, info_v = venv.reset(seed=3)
    layout = venv.unwrapped.layout
    state0 = layout.split(obs_v)["state"]
    obs, info = env.reset(options={"x0": state0[1], "theta": info_v["oracle"]["true_parameters"][1]})
    np.testing.assert_allclose(obs, obs_v[1], atol=1e-6)
    for _ in range(5):
        a = np.array([[0.5], [1.0]], dtype=np.float32)
        obs_v, r_v, *_ = venv.step(a)
        obs, r, *_ = env.step(a[1])
    np.testing.assert_allclose(obs, obs_v[1], atol=1e-5)
    assert abs(r - r_v[1]) < 1e-6


def test_episode_truncates_and_vector_env_autoresets():
    venv = BayesInverseVectorEnv(num_envs=2, scenario="highway")
    venv.reset(seed=0)
    steps = venv.scenario.episode_steps
    for k in range(steps):
        _, _, term, trunc, _ = venv.step(np.zeros((2, 1), dtype=np.float32))
        assert trunc.all() == (k == steps - 1) and not term.any()
    obs, rew, term, trunc, info = venv.step(np.zeros((2, 1), dtype=np.float32))  # NEXT_STEP autoreset
    assert (rew == 0).all() and not trunc.any() and (info["t"] == 0).all()
    assert (venv.unwrapped.layout.split(obs)["valid"] == 0).all()


def test_seeded_multi_step_determinism():
    def rollout(seed):
        env = gym.make("BayesInverse/Intersection-v0")
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        for _ in range(12):
            obs, *_ = env.step(env.action_space.sample())
            out.append(obs)
        return np.stack(out)

    a, b = rollout(11), rollout(11)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - rollout(12)).max() > 1e-3


def test_bad_actions_and_reset_options():
    env = gym.make("BayesInverse/Intersection-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(2,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"goal": 1})
    _, _, _, _, info = env.step(np.array([1.0, 0.0]))  # out of bounds: clipped
    assert info["clipped_actions"] == 1


def test_the_vector_env_takes_one_seed_per_episode_as_sync_vector_env_does():
    """``reset(seed=[s0, s1, s2])``: episode i is what the single environment reset with
    ``seeds[i]`` starts, and so are the next resets without a seed (each episode's generator goes
    on); an int keeps the batch's one generator; a list of the wrong length is refused."""
    seeds = [1, 2, 3]
    venv = BayesInverseVectorEnv(num_envs=3, scenario="highway", oracle=True)
    obs, info = venv.reset(seed=seeds)
    again, _ = venv.reset()
    for i, s in enumerate(seeds):
        single = gym.make("BayesInverse/Highway-v0", oracle=True)
        o, inf = single.reset(seed=s)
        np.testing.assert_array_equal(obs[i], o)
        np.testing.assert_array_equal(info["oracle"]["true_parameters"][i], inf["oracle"]["true_parameters"])
        np.testing.assert_array_equal(again[i], single.reset()[0])
    batch, _ = venv.reset(seed=1)
    np.testing.assert_array_equal(batch, BayesInverseVectorEnv(num_envs=3, scenario="highway").reset(seed=1)[0])
    assert not np.array_equal(batch[1], obs[1])  # one generator for the batch, not per episode
    with pytest.raises(ValueError, match="list of 3 ints or None"):
        venv.reset(seed=[1, 2])
    with pytest.raises(ValueError, match="list of 3 ints or None"):
        venv.reset(seed=[1, 2, "x"])


@pytest.mark.parametrize("env_id, scenario", sorted(ENVIRONMENTS.items()))
def test_the_registered_spec_has_the_episode_length(env_id, scenario):
    """``env.spec.max_episode_steps`` is the scenario's episode length, and the episode truncates
    there (once, by the env and Gymnasium's time limit together); the native vector env accepts
    the same limit and refuses another."""
    from bayes_inverse.envs.scenarios import make_scenario

    steps = make_scenario(scenario).episode_steps
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == steps
    env.reset(seed=0)
    a = np.zeros(env.action_space.shape, dtype=np.float32)
    truncs = [env.step(a)[3] for _ in range(steps)]
    assert truncs[-1] and not any(truncs[:-1])
    venv = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point")
    assert venv.unwrapped.scenario.episode_steps == steps
    with pytest.raises(ValueError, match="max_episode_steps"):
        BayesInverseVectorEnv(num_envs=2, scenario=scenario, max_episode_steps=steps + 1)
