import numpy as np
import pytest
import torch
from bayes_inverse.envs.scenarios import SCENARIOS, make_scenario
from bayes_inverse.solver import solve


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenario_declarations_are_consistent(name):
    sc = make_scenario(name)
    rng = np.random.default_rng(0)
    x0, theta, modes = sc.sample_episodes(rng, 64)
    assert x0.shape == (64, sc.state_dim) and theta.shape == (64, sc.game.param_dim) and modes.shape == (64,)
    hidden = sc.hidden(theta)
    assert hidden.shape == (64, sc.hidden_dim)
    assert (hidden >= sc.hidden_low - 1e-12).all() and (hidden <= sc.hidden_high + 1e-12).all()
    assert set(np.unique(modes)) <= set(range(len(sc.mode_names)))
    assert sc.observe(x0).shape == (64, sc.feature_dim)
    assert sc.positions(x0).shape[:2] == (64, sc.num_players)
    assert sc.robot not in sc.humans and len(sc.humans) == sc.num_players - 1
    sol = solve(sc.game, torch.as_tensor(x0[:8]), torch.as_tensor(theta[:8]))
    assert sol.converged.all()


def test_intersection_prior_matches_the_reference():
    sc = make_scenario("intersection")
    theta, modes = sc.sample_parameters(np.random.default_rng(1), 20000)
    goal = sc.hidden(theta)
    assert abs(modes.mean() - 0.5) < 0.02
    left, straight = goal[modes == 0], goal[modes == 1]
    np.testing.assert_allclose(left.mean(0), [0.45, -0.15], atol=2e-3)
    np.testing.assert_allclose(straight.mean(0), [-0.15, -0.45], atol=2e-3)
    np.testing.assert_allclose(left.std(0), [0.0188, 0.0233], rtol=0.05)
    np.testing.assert_allclose(straight.std(0), [0.0233, 0.0188], rtol=0.05)
    x0 = sc.sample_initial_states(np.random.default_rng(2), 1000)
    assert x0[:, 1].min() >= -2 / 1.94 and x0[:, 1].max() <= -2 / 2.55
    np.testing.assert_allclose(x0[0, 4:], [-0.08, 0.8, 0.0, -np.pi / 2])


def test_highway_prior_is_the_bimodal_mixture():
    sc = make_scenario("highway")
    theta, modes = sc.sample_parameters(np.random.default_rng(3), 20000)
    v = theta[:, 1]
    np.testing.assert_allclose([v[modes == 0].mean(), v[modes == 1].mean()], [6.0, 14.0], atol=0.05)
    np.testing.assert_allclose([v[modes == 0].std(), v[modes == 1].std()], [1.0, 1.0], atol=0.05)
    assert theta[:, 0].min() >= 0 and theta[:, 0].max() <= 20 and abs(theta[:, 0].mean() - 10) < 0.2


def test_intersection4_humans_are_rotations_of_the_reference_human():
    sc = make_scenario("intersection4")
    x0 = sc.sample_initial_states(np.random.default_rng(0), 1)[0]
    np.testing.assert_allclose(x0[4:8], [-0.08, 0.8, 0.0, -np.pi / 2], atol=1e-12)  # from the north
    np.testing.assert_allclose(x0[8:12], [-0.8, -0.08, 0.0, 0.0], atol=1e-12)  # from the west
    np.testing.assert_allclose(x0[12:16], [0.8, 0.08, 0.0, np.pi], atol=1e-12)  # from the east
    theta, modes = sc.sample_parameters(np.random.default_rng(1), 4000)
    west = theta[:, 4:6]
    straight = (modes >> 1) & 1 == 1
    np.testing.assert_allclose(west[straight].mean(0), [0.45, -0.15], atol=3e-3)
    np.testing.assert_allclose(west[~straight].mean(0), [0.15, 0.45], atol=3e-3)


def test_config_mismatch_is_refused():
    a = make_scenario("intersection")
    b = make_scenario("highway")
    a.check_config(make_scenario("intersection").config())
    with pytest.raises(ValueError, match="different configuration"):
        a.check_config(b.config())
    with pytest.raises(ValueError, match="unknown scenario"):
        make_scenario("roundabout")
