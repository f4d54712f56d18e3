"""The simulation's own physical limits: every player's applied control keeps its state within
its model's bounds (the bounds the game's players plan within), whatever the action asked."""
import gymnasium as gym
import numpy as np
import pytest
import torch
from bayes_inverse.envs import BatchedSimulation, intersection_v0, make_scenario
from bayes_inverse.envs.core import BOUND_TOLERANCE
from bayes_inverse.envs.scenarios import SCENARIOS
from bayes_inverse.solver import DoubleIntegrator, KinematicBicycle

import bayes_inverse  # noqa: F401  (registers the environments)


def within(sim) -> bool:
    lo, hi = sim.state_bounds
    X = sim.states[:, : sim.t + 1].numpy()
    return bool(((X >= lo - BOUND_TOLERANCE) & (X <= hi + BOUND_TOLERANCE)).all())


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
@pytest.mark.parametrize("policy", ["full_brake", "full_throttle", "random"])
def test_extreme_and_random_actions_keep_every_state_within_bounds(scenario, policy):
    """Held full braking or throttle, or random actions over the whole box: every state of every
    episode stays within bounds, and the limited steps are counted as clipped."""
    sc = make_scenario(scenario)
    env = gym.make(f"BayesInverse/{sc.env_name}-v0", terminate_on_contact=False)  # whole episodes
    space = env.action_space
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=3)
    for _ in range(sc.episode_steps):
        if policy == "random":
            a = rng.uniform(space.low, space.high).astype(np.float32)
        else:
            a = (space.low if policy == "full_brake" else space.high).copy()
            a[1:] = 0.0  # no steering
        obs, reward, terminated, truncated, info = env.step(a)
        assert env.observation_space.contains(obs) or not np.isfinite(env.observation_space.high).all()
    sim = env.unwrapped.sim
    assert within(sim)
    if policy != "random":  # held at a bound, the speed reaches its limit and the action is limited there
        assert info["clipped_actions"] > 0


def test_the_highway_robot_no_longer_reverses_through_the_human():
    """The issue's case: held full braking drove the robot to -31 m/s and through the human."""
    env = gym.make("BayesInverse/Highway-v0", terminate_on_contact=False)
    env.reset(seed=0)
    for _ in range(40):
        *_, info = env.step(np.array([-8.0], dtype=np.float32))
    v = env.unwrapped.sim.states[0, :, 1].numpy()
    assert v.min() >= 0.0 and info["min_distance"] > 1.0


def test_the_humans_obey_the_bounds_as_external_players_too():
    """PettingZoo with external humans: their pushed-too-far controls are limited as the robot's."""
    env = intersection_v0.parallel_env(external_humans=True, terminate_on_contact=False)
    env.reset(seed=1)
    for _ in range(40):
        _, _, _, _, infos = env.step({a: np.array([0.12, 0.0], dtype=np.float32) for a in env.agents})
    sim = env.sim
    assert within(sim) and np.abs(sim.states[0, :, 6].numpy()).max() <= 0.2 + BOUND_TOLERANCE
    assert infos["human"]["clipped_actions"] > 0


def test_limits_act_only_on_violations_larger_than_the_tolerance():
    """A plan that meets a speed bound to 1e-9 is applied unchanged; one that overshoots it by
    more is limited onto the bound exactly; the control box still clips."""
    bike = KinematicBicycle(dt=0.1, state_lower=(-np.inf, -np.inf, -0.2, -np.inf), state_upper=(np.inf, np.inf, 0.2, np.inf),
                            control_lower=(-0.12, -0.785), control_upper=(0.12, 0.785))
    x = torch.tensor([[0.0, 0.0, 0.19, 0.0], [0.0, 0.0, 0.19, 0.0], [0.0, 0.0, -0.19, 0.0]], dtype=torch.float64)
    u = torch.tensor([[0.1 + 1e-8, 0.0], [0.12, 0.3], [-0.12, 2.0]], dtype=torch.float64)  # v' = 0.2 + 1e-9, 0.202, -0.202
    lim, changed = bike.limit_control(x, u, BOUND_TOLERANCE)
    assert changed.tolist() == [False, True, True]
    torch.testing.assert_close(lim[0], u[0], rtol=0, atol=0)
    v1 = bike.step(x, lim)[:, 2]
    torch.testing.assert_close(v1[1:], torch.tensor([0.2, -0.2], dtype=torch.float64))
    assert lim[2, 1].item() == 0.785  # the steering box
    di = DoubleIntegrator(1, dt=0.2, state_lower=(-np.inf, 0.0), state_upper=(np.inf, 20.0), control_lower=(-8.0,),
                          control_upper=(8.0,))
    assert di.integrator_rows() == ((1, 0, 0.2),)
    lim, changed = di.limit_control(torch.tensor([[0.0, 1.0]], dtype=torch.float64), torch.tensor([[-8.0]], dtype=torch.float64))
    assert changed.item() and di.step(torch.tensor([[0.0, 1.0]], dtype=torch.float64), lim)[0, 1].item() == pytest.approx(0.0, abs=1e-15)


def test_initial_states_outside_the_bounds_are_refused():
    sc = make_scenario("highway")
    sim = BatchedSimulation(sc, 1)
    x0 = sc.sample_initial_states(np.random.default_rng(0), 1)
    x0[0, 1] = -3.0  # the robot's speed
    with pytest.raises(ValueError, match=r"x0 of episode 0 is outside the state bounds of 'highway': robot.v = -3.0"):
        sim.reset(np.random.default_rng(0), x0=x0)
    env = gym.make("BayesInverse/Intersection-v0")
    obs, _ = env.reset(seed=0)
    x = env.unwrapped.layout.split(obs)["state"].copy()
    x[2] = 0.5  # the robot's speed, beyond the game's 0.2
    with pytest.raises(ValueError, match=r"reset option x0: entry 2 = 0.5 is outside \[-0.2, 0.2\]"):
        env.reset(seed=0, options={"x0": x})


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_every_observation_entry_is_bounded_and_the_checkers_do_not_warn(scenario):
    """Finite bounds on every entry, a draw of the scenario's episodes inside them, and neither
    Gymnasium's nor PettingZoo's checker warns about infinite bounds."""
    import importlib
    import warnings

    from gymnasium.utils.env_checker import check_env
    from pettingzoo.test import parallel_api_test

    sc = make_scenario(scenario)
    env = gym.make(f"BayesInverse/{sc.env_name}-v0", terminate_on_contact=False)  # whole episodes
    space = env.observation_space
    assert np.isfinite(space.low).all() and np.isfinite(space.high).all() and (space.low < space.high).all()
    theta, _ = sc.sample_parameters(np.random.default_rng(0), 2000)
    x0 = sc.sample_initial_states(np.random.default_rng(1), 2000, theta)
    for box, v in ((sc.initial_state_box(), x0), (sc.parameter_box(), theta)):
        assert ((v >= box[0] - 1e-12) & (v <= box[1] + 1e-12)).all()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
        parallel_api_test(importlib.import_module(f"bayes_inverse.envs.{scenario}_v0").parallel_env(), num_cycles=3)
    assert not [w for w in caught if "infinity" in str(w.message) or "precision" in str(w.message)], [str(w.message) for w in caught]


def test_reset_options_outside_the_bounds_are_refused():
    env = gym.make("BayesInverse/Highway-v0")
    with pytest.raises(ValueError, match=r"reset option theta: entry 0 = 25.0 is outside \[0, 20\]"):
        env.reset(options={"theta": [25.0, 5.0]})
    obs, _ = env.reset(seed=0)
    x = env.unwrapped.layout.split(obs)["state"].copy()
    x[0] = 1e4  # the robot 10 km down the road
    with pytest.raises(ValueError, match="reset option x0: entry 0"):
        env.reset(options={"x0": x})
