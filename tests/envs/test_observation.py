"""The observation holds what a policy may use, under names; info holds diagnostics."""
import gymnasium as gym
import numpy as np
import pytest
from bayes_inverse.envs import ObservationLayout, make_scenario
from bayes_inverse.envs.intersection_v0 import parallel_env
from bayes_inverse.envs.scenarios import SCENARIOS
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import FlattenObservation, RescaleAction

import bayes_inverse  # noqa: F401


@pytest.mark.parametrize("env_id", ["BayesInverse/Intersection-v0", "BayesInverse/Highway-v0", "BayesInverse/Intersection4-v0"])
def test_named_fields_are_the_exact_state_and_the_known_parameters(env_id):
    env = gym.make(env_id)
    obs, info = env.reset(seed=2)
    u = env.unwrapped
    sc, layout = u.scenario, u.layout
    assert obs.dtype == np.float64 and len(layout.names) == layout.dim == obs.shape[0]
    np.testing.assert_array_equal(layout.split(obs)["state"], u.sim.state[0].numpy())  # no float32 round trip
    theta = u.sim.theta[0].numpy()
    for key in sc.game.parameters.keys:
        sl = sc.game.parameters.slice(key)
        if set(range(sl.start, sl.stop)) & set(sc.hidden_indices):
            with pytest.raises(KeyError, match="no observation field"):
                layout.get(obs, key)  # the hidden parameters are not observed
        else:
            np.testing.assert_array_equal(layout.get(obs, key), theta[sl])
    np.testing.assert_array_equal(layout.known_parameters(obs, sc.game.param_dim), info["known_parameters"])
    name = f"{sc.player_names[sc.robot]}.{sc.game.dynamics.subsystems[sc.robot].state_names[1]}"
    assert layout.get(obs, name) == u.sim.state[0, sc.state_slice(sc.robot)][1].item()


def test_the_highway_reward_depends_on_the_observed_reference_speed():
    env = gym.make("BayesInverse/Highway-v0")
    obs, _ = env.reset(seed=0)
    layout = env.unwrapped.layout
    v_ref, v = layout.get(obs, "robot.v_ref")[0], layout.get(obs, "robot.v")
    assert abs(v - v_ref) < 1e-12  # the robot starts at its reference speed: tracking it costs nothing
    _, r_hold, *_ = env.step(np.zeros(1, dtype=np.float32))
    env.reset(seed=0)
    _, r_push, *_ = env.step(np.full(1, 8.0, dtype=np.float32))
    assert r_hold > r_push  # leaving the observed reference speed is penalized


def test_human_agents_observe_all_parameters():
    env = parallel_env(external_humans=True, oracle=True)
    obs, infos = env.reset(seed=1)
    sc = env.scenario
    robot, human = sc.player_names[sc.robot], sc.player_names[sc.humans[0]]
    assert env.observation_space(human).shape[0] == env.observation_space(robot).shape[0] + sc.hidden_dim
    human_layout = ObservationLayout.of(sc, sc.humans[0])
    np.testing.assert_array_equal(human_layout.split(obs[human])["known"], infos[human]["oracle"]["true_parameters"])


def test_rescaled_and_flattened_wrappers_pass_the_checker():
    env = RescaleAction(gym.make("BayesInverse/Intersection-v0"), np.float32(-1.0), np.float32(1.0))
    assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    env.step(np.ones(env.action_space.shape, dtype=np.float32))  # full throttle, full steering
    x = env.unwrapped.sim.states[0, 1, env.unwrapped.scenario.state_slice(0)].numpy()
    assert x[2] > env.unwrapped.sim.states[0, 0, 2].item()  # accelerated
    flat = FlattenObservation(gym.make("BayesInverse/Highway-v0"))
    assert flat.observation_space.shape == flat.unwrapped.observation_space.shape


def test_layout_names_unknown_fields_clearly():
    layout = ObservationLayout.of(make_scenario("intersection"))
    with pytest.raises(KeyError, match=r"state components .*robot.px"):
        layout.get(np.zeros(layout.dim), "robot.speed")


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_every_name_of_the_layout_is_a_key_of_get(scenario):
    """``layout.names`` names each entry of the observation; ``layout.get`` takes each of them
    and returns that entry."""
    env = gym.make(f"BayesInverse/{SCENARIOS[scenario].env_name}-v0")
    obs, _ = env.reset(seed=1)
    layout = env.unwrapped.layout
    assert len(set(layout.names)) == layout.dim
    for i, name in enumerate(layout.names):
        assert layout.get(obs, name) == obs[i], name
    batch = np.stack([obs, 2 * obs])
    np.testing.assert_array_equal(layout.get(batch, layout.names[3]), batch[:, 3])


def test_the_truth_is_in_info_only_under_the_oracle_channel():
    """By default no shell's info holds a hidden parameter or the mode; made with
    ``oracle=True`` they are under ``info["oracle"]`` and equal the simulation's own."""
    from bayes_inverse.envs.shell import ORACLE_KEYS
    from bayes_inverse.envs.vector_env import BayesInverseVectorEnv

    def infos(oracle):
        env = gym.make("BayesInverse/Intersection-v0", oracle=oracle)
        _, a = env.reset(seed=0)
        _, _, _, _, b = env.step(np.zeros(2, dtype=np.float32))
        venv = BayesInverseVectorEnv(num_envs=2, oracle=oracle)
        _, c = venv.reset(seed=0)
        par = parallel_env(external_humans=True, oracle=oracle)
        _, d = par.reset(seed=0)
        return (a, env.unwrapped.sim, 0), (b, env.unwrapped.sim, 0), (c, venv.sim, slice(None)), (d["human"], par.sim, 0)

    for info, _, _ in infos(False):
        assert "oracle" not in info and not set(ORACLE_KEYS) & set(info), sorted(info)
    for info, sim, i in infos(True):
        o = info["oracle"]
        np.testing.assert_array_equal(o["true_parameters"], sim.theta.numpy()[i])
        np.testing.assert_array_equal(o["hidden_parameters"], sim.scenario.hidden(sim.theta.numpy())[i])
        np.testing.assert_array_equal(o["mode"], sim.modes.numpy()[i])
