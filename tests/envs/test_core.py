import math

import numpy as np
import pytest
import torch
from bayes_inverse.envs import BatchedSimulation, make_scenario
from bayes_inverse.solver import SolverOptions


@pytest.fixture(scope="module")
def intersection():
    return make_scenario("intersection")


def test_robot_state_follows_the_bicycle_update(intersection):
    sim = BatchedSimulation(intersection, 3)
    sim.reset(np.random.default_rng(0))
    a = torch.tensor([[0.1, 0.2], [-0.05, -0.3], [0.12, 0.0]], dtype=torch.float64)
    x = sim.state[:, :4].clone()
    sim.step({0: a})
    y = sim.state[:, :4]
    for i in range(3):
        px, py, v, th = x[i].tolist()
        acc, phi = a[i].tolist()
        v1 = v + acc * 0.1
        th1 = th + v / 0.1 * math.tan(phi) * 0.1
        expected = [px + math.cos(th1) * v1 * 0.1, py + math.sin(th1) * v1 * 0.1, v1, th1]
        np.testing.assert_allclose(y[i].numpy(), expected, atol=1e-12)


def test_highway_state_follows_the_double_integrator():
    sc = make_scenario("highway")
    sim = BatchedSimulation(sc, 2)
    sim.reset(np.random.default_rng(0))
    x = sim.state[:, :2].clone()
    sim.step({0: torch.tensor([[2.0], [-3.0]])})
    y = sim.state[:, :2]
    np.testing.assert_allclose(y[:, 1].numpy(), (x[:, 1] + torch.tensor([0.2, -0.3])).numpy(), atol=1e-12)
    np.testing.assert_allclose(y[:, 0].numpy(), (x[:, 0] + 0.1 * x[:, 1] + 0.5 * 0.01 * torch.tensor([2.0, -3.0])).numpy(), atol=1e-12)


def test_bad_actions(intersection):
    sim = BatchedSimulation(intersection, 2)
    sim.reset(np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"must have shape \(2, 2\), got \(2, 3\)"):
        sim.step({0: np.zeros((2, 3))})
    with pytest.raises(ValueError, match="NaN"):
        sim.step({0: np.array([[0.0, np.nan], [0.0, 0.0]])})
    with pytest.raises(ValueError, match="missing"):
        sim.step({})
    # out of bounds: clipped to the bounds and counted
    sim.step({0: np.array([[5.0, 0.0], [0.0, -3.0]])})
    torch.testing.assert_close(sim.controls[:, 0, :2], torch.tensor([[0.12, 0.0], [0.0, -math.pi / 4]], dtype=torch.float64))
    assert sim.clipped.tolist() == [1, 1]


def test_human_with_a_known_goal_reaches_it(intersection):
    """Each human ends within 0.03 of its own goal (a left turn and a straight one, and the same
    two with goals moved by 0.04 per coordinate, two per-mode standard deviations), and nearer
    its own goal than its twin's: the end point tracks the goal, not the mode."""
    theta, modes = intersection.sample_parameters(np.random.default_rng(5), 2, modes=np.array([0, 1]))
    x0 = intersection.sample_initial_states(np.random.default_rng(5), 2, theta)
    moved = theta.copy()
    moved[:, 2:] += [[0.04, -0.04], [0.04, 0.04]]
    sim = BatchedSimulation(intersection, 4, external=())  # both play the game: ground truth
    sim.reset(np.random.default_rng(5), x0=np.concatenate([x0, x0]), theta=np.concatenate([theta, moved]),
              modes=np.concatenate([modes, modes]))
    while not sim.done:
        sim.step({})
    final, goals = sim.state[:, 4:6].numpy(), np.concatenate([theta, moved])[:, 2:]
    np.testing.assert_allclose(final, goals, atol=0.03)
    twin = np.roll(goals, 2, axis=0)
    assert (np.linalg.norm(final - goals, axis=1) < np.linalg.norm(final - twin, axis=1)).all()
    assert sim.fallbacks.sum() == 0


def test_failed_human_solves_fall_back_to_braking(intersection):
    sim = BatchedSimulation(intersection, 2, solver_options=SolverOptions(max_iter=1, retry=False))
    x0 = intersection.sample_initial_states(np.random.default_rng(0), 2)
    x0[:, 6] = 0.15  # the human is moving
    sim.reset(np.random.default_rng(0), x0=x0)
    sim.step({0: np.zeros((2, 2))})
    assert sim.fallbacks.tolist() == [1, 1]
    torch.testing.assert_close(sim.controls[:, 0, 2:], torch.tensor([[-0.12, 0.0], [-0.12, 0.0]], dtype=torch.float64))


def test_seeded_episodes_are_reproducible(intersection):
    def run(seed):
        sim = BatchedSimulation(intersection, 3)
        sim.reset(np.random.default_rng(seed))
        rng = np.random.default_rng(100)
        while not sim.done:
            sim.step({0: rng.uniform(-0.1, 0.1, (3, 2))})
        return sim.states.clone()

    a, b, c = run(7), run(7), run(8)
    torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert (a - c).abs().max() > 1e-3


def test_window_is_the_fixed_lag_buffer(intersection):
    sim = BatchedSimulation(intersection, 1)
    sim.reset(np.random.default_rng(0))
    feats, before, valid = sim.window()
    assert valid.item() == 0 and torch.equal(feats[0, -1], intersection.observe(sim.states[0, 0]))
    for _ in range(20):
        sim.step({0: np.zeros((1, 2))})
    feats, before, valid = sim.window()
    W = intersection.window
    torch.testing.assert_close(feats[0], intersection.observe(sim.states[0, 20 - W + 1 : 21]))
    torch.testing.assert_close(before[0], sim.states[0, 20 - W])
    assert valid.item() == W
