"""Reset options (``modes``, ``theta``) and the dtypes of actions, across the shells."""
import gymnasium as gym
import numpy as np
import pytest
import torch
from bayes_inverse.envs import highway_v0, intersection_v0, make_scenario
from bayes_inverse.envs.core import BatchedSimulation
from bayes_inverse.envs.scenarios import SCENARIOS
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv

import bayes_inverse  # noqa: F401  (registers the environments)


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_mode_of_recovers_the_sampled_modes(scenario):
    sc = make_scenario(scenario)
    theta, modes = sc.sample_parameters(np.random.default_rng(7), 2000)
    np.testing.assert_array_equal(sc.mode_of(theta), modes)


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
@pytest.mark.parametrize("mode", [0, 1])
def test_modes_fix_the_drawn_parameters_of_the_vector_env(scenario, mode):
    venv = BayesInverseVectorEnv(num_envs=64, scenario=scenario, oracle=True)
    sc = venv.scenario
    _, info = venv.reset(seed=0, options={"modes": np.full(64, mode)})
    info = info["oracle"]
    assert (info["mode"] == mode).all() and set(info["mode_name"]) == {sc.mode_names[mode]}
    # every hidden parameter lies within 6 standard deviations of its mode's component
    ref, _ = sc.sample_parameters(np.random.default_rng(1), 4000, modes=np.full(4000, mode))
    ref = sc.hidden(ref)
    z = np.abs(info["hidden_parameters"] - ref.mean(0)) / ref.std(0)
    assert z.max() < 6, z.max()
    np.testing.assert_array_equal(sc.mode_of(info["true_parameters"]), mode)  # the scenario's own assignment


def test_modes_fix_the_drawn_parameters_of_the_single_env():
    env = gym.make("BayesInverse/Intersection-v0", oracle=True).unwrapped
    for seed in range(16):
        for modes in ([1], 1, np.array([1])):
            _, info = env.reset(seed=seed, options={"modes": modes})
            info = info["oracle"]
            assert info["mode"] == 1 and info["mode_name"] == "straight"
            assert info["true_parameters"][3] < -0.3  # a straight goal is far south (mean y = -0.45)
            assert env.scenario.mode_of(info["true_parameters"][None])[0] == 1


def test_theta_without_modes_gets_its_mode():
    sc = make_scenario("intersection")
    straight, _ = sc.sample_parameters(np.random.default_rng(0), 1, modes=np.array([1]))
    left, _ = sc.sample_parameters(np.random.default_rng(0), 1, modes=np.array([0]))
    env = gym.make("BayesInverse/Intersection-v0", oracle=True).unwrapped
    _, info = env.reset(seed=0, options={"theta": straight[0]})
    assert info["oracle"]["mode"] == 1 and info["oracle"]["mode_name"] == "straight"
    _, info = env.reset(seed=0, options={"theta": left[0]})
    assert info["oracle"]["mode"] == 0 and info["oracle"]["mode_name"] == "left"
    # vector env and the core, batched
    theta, modes = sc.sample_parameters(np.random.default_rng(1), 32)
    venv = BayesInverseVectorEnv(num_envs=32, scenario="intersection", oracle=True)
    _, info = venv.reset(seed=0, options={"theta": theta})
    np.testing.assert_array_equal(info["oracle"]["mode"], modes)
    sim = BatchedSimulation(sc, 32)
    sim.reset(np.random.default_rng(0), theta=theta)
    np.testing.assert_array_equal(sim.modes.numpy(), modes)


def test_theta_without_modes_in_the_parallel_env_and_the_highway():
    sc = make_scenario("highway")
    theta, modes = sc.sample_parameters(np.random.default_rng(2), 2, modes=np.array([1, 0]))
    env = highway_v0.parallel_env(oracle=True)
    for i in range(2):
        _, infos = env.reset(seed=0, options={"theta": theta[i]})
        o = infos["robot"]["oracle"]
        assert o["mode"] == modes[i] and o["mode_name"] == sc.mode_names[modes[i]]
    _, infos = env.reset(seed=0, options={"modes": [1]})
    assert infos["robot"]["oracle"]["mode_name"] == "fast" and infos["robot"]["oracle"]["hidden_parameters"][0] > 10


@pytest.mark.parametrize("bad, match", [
    ([5], r"0\.\.1"), ([-1], r"0\.\.1"), ([0.0], "dtype float"), ([True], "dtype bool"), (["left"], "dtype <U"),
    ([0, 1], r"shape \(1,\)"),
])
def test_invalid_modes_are_value_errors_naming_the_valid_range(bad, match):
    env = gym.make("BayesInverse/Intersection-v0").unwrapped
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options={"modes": bad})
    penv = intersection_v0.parallel_env()
    with pytest.raises(ValueError, match=match):
        penv.reset(seed=0, options={"modes": bad})


def test_invalid_modes_in_the_vector_env_and_the_core():
    venv = BayesInverseVectorEnv(num_envs=4, scenario="intersection4")
    with pytest.raises(ValueError, match=r"integers in 0\.\.7 .*got \[8\]"):
        venv.reset(seed=0, options={"modes": [0, 1, 8, 2]})
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        venv.reset(seed=0, options={"modes": [0, 1]})
    sim = BatchedSimulation(make_scenario("highway"), 2)
    with pytest.raises(ValueError, match=r"0\.\.1 \(0: slow, 1: fast\)"):
        sim.reset(np.random.default_rng(0), modes=np.array([0, 2]))
    theta, _ = sim.scenario.sample_parameters(np.random.default_rng(0), 2)
    with pytest.raises(ValueError, match=r"0\.\.1"):  # also with theta given
        sim.reset(np.random.default_rng(0), theta=theta, modes=np.array([5, 0]))


BAD_ACTIONS = [
    np.array([True, False]),
    np.array([1 + 0j, 0j]),
    np.array(["0.1", "0.0"]),
    ["0.1", "0.0"],
    np.array([0.1, 0.0], dtype=object),
    torch.tensor([True, False]),
    torch.tensor([0.1 + 0j, 0j]),
]


@pytest.mark.parametrize("action", BAD_ACTIONS, ids=lambda a: f"{type(a).__name__}-{a.dtype if hasattr(a, 'dtype') else 'list'}")
def test_odd_action_dtypes_are_refused_everywhere(action):
    env = gym.make("BayesInverse/Intersection-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"real float array of shape \(2,\)"):
        env.step(action)
    venv = BayesInverseVectorEnv(num_envs=1, scenario="intersection")
    venv.reset(seed=0)
    batched = action[None] if hasattr(action, "dtype") else [action]
    with pytest.raises(ValueError, match=r"real float array of shape \(1, 2\)"):
        venv.step(batched)
    penv = intersection_v0.parallel_env()
    penv.reset(seed=0)
    with pytest.raises(ValueError, match=r"real float array of shape \(2,\)"):
        penv.step({"robot": action})
    sim = BatchedSimulation(env.scenario, 1)
    sim.reset(np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"real float array of shape \(1, 2\)"):
        sim.step({0: batched})


def test_integer_and_float_actions_are_accepted():
    env = gym.make("BayesInverse/Highway-v0").unwrapped
    env.reset(seed=0)
    for a in (np.array([1]), np.array([1], dtype=np.uint8), np.array([0.5], dtype=np.float32), [0.5], torch.tensor([0.25])):
        env.step(a)
    assert env.sim.controls[0, :5, 0].tolist() == [1.0, 1.0, 0.5, 0.5, 0.25]


@pytest.mark.parametrize("options", [5, "abc", [("modes", [0])], (("modes", 0),), 1.5])
def test_options_that_are_not_a_dict_are_value_errors_naming_the_type(options):
    """Every shell refuses reset options that are not a mapping (a list of pairs included),
    naming what came, and leaves the running episode as it was."""
    kind = type(options).__name__
    env = gym.make("BayesInverse/Highway-v0")
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match=rf"reset options must be a dict \(or None\), got {kind}"):
        env.reset(seed=0, options=options)
    np.testing.assert_array_equal(env.unwrapped._obs(), obs)
    venv = BayesInverseVectorEnv(num_envs=2, scenario="highway")
    with pytest.raises(ValueError, match=rf"got {kind}"):
        venv.reset(seed=0, options=options)
    par = highway_v0.parallel_env()
    with pytest.raises(ValueError, match=rf"got {kind}"):
        par.reset(seed=0, options=options)
    assert env.reset(seed=0, options=None)[0].shape == obs.shape and env.reset(seed=0, options={})[0].shape == obs.shape
