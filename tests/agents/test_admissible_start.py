"""Planning from a state the game admits (``PlannerSettings(start_state="admissible")``,
``Scenario.admissible_states``): for noisy observations, where a human observed across its
lane's wall makes the planning game infeasible."""
import numpy as np
import pytest
import torch
from bayes_inverse.agents import PlannerSettings, make
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv


def _union(sc, x, k):
    """The game's smooth lane-union constraint of human ``k`` (player k + 1) at joint states ``x``."""
    cfg = sc.settings.game
    o = sc.game.structure.xoff[k + 1]
    return sc.approaches[k].lane_union(cfg.geometry, k + 1, cfg.union_sharpness).evaluate(x[:, o:o + 2], None)[0][:, 0]


def test_a_human_across_its_wall_is_moved_inside_and_admissible_states_stay():
    sc = make_scenario("intersection")
    x0 = torch.as_tensor(sc.sample_initial_states(np.random.default_rng(0), 3))
    x = x0.clone()
    x[1, 4] += 0.01  # the standing human 0.01 across its wall (it starts on it, px = -r)
    x[2, 0] += 0.3  # the robot anywhere: never moved
    out = sc.admissible_states(x, observer=sc.robot)
    assert torch.equal(out[0], x0[0]) and torch.equal(out[2], x[2])  # admitted: bit for bit as they were
    assert out[1, 4] == pytest.approx(-0.08 - 0.005) and torch.equal(out[1, 5:], x[1, 5:])
    assert _union(sc, out, 0).min() > 0


def test_the_four_player_humans_are_moved_along_their_own_walls():
    sc = make_scenario("intersection4")
    x = torch.as_tensor(sc.sample_initial_states(np.random.default_rng(1), 2))
    g = torch.Generator().manual_seed(2)
    for k in range(3):
        o = sc.game.structure.xoff[k + 1]
        x[:, o:o + 2] += 0.02 * torch.randn(2, 2, generator=g, dtype=x.dtype)
    out = sc.admissible_states(x, observer=sc.robot)
    for k in range(3):
        assert (_union(sc, out, k) >= -1e-12).all()
        moved = (out - x).abs().amax(-1)
        assert (moved < 0.05).all()  # the nearest wall: a small move


def test_speeds_past_a_bound_come_back_to_it_for_the_others_only():
    sc = make_scenario("highway")
    x = torch.tensor([[0.0, -0.5, -20.0, -0.7]], dtype=torch.float64)  # robot and human speeds below 0
    out = sc.admissible_states(x, observer=sc.robot)
    assert out[0, 1] == -0.5 and out[0, 3] == 0.0


def _unconverged_first_steps(start_state: str, steps: int = 12) -> int:
    sc = make_scenario("intersection")
    agent = make("GT", sc, settings=PlannerSettings(start_state=start_state))
    env = BayesInverseVectorEnv(num_envs=4, scenario=sc, oracle=True, terminate_on_contact=False,
                                observation_noise=[0.0, 0.012, 0.033, 0.040])
    obs, info = env.reset(seed=[0, 1, 2, 3])
    agent.reset(obs, info, seeds=[0, 1, 2, 3])
    failed = 0
    for _ in range(steps):
        u = agent.act(obs, info)
        failed += int((~agent.last_solution.converged).sum())
        obs, _, _, _, info = env.step(u)
    return failed


def test_planning_from_admissible_states_removes_the_noisy_start_failures():
    assert _unconverged_first_steps("observed") >= 5  # the standing human observed across its wall
    assert _unconverged_first_steps("admissible") == 0


def test_an_unknown_start_state_is_refused():
    with pytest.raises(ValueError, match="start_state"):
        PlannerSettings(start_state="filtered")
