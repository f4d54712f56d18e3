import math

import pytest
import torch
from bayes_inverse.solver import SolverOptions, multi_hypothesis_game, solve

TIGHT = SolverOptions(tol=1e-12, max_iter=80)  # near bounds the iterate is off by ~ tol / (slack * curvature)


@pytest.mark.parametrize("branching_time", [15, 6, 1])
def test_identical_hypotheses_give_the_base_game(intersection_game, instances, branching_time):
    x0, th = instances(6, seed=21)
    base = solve(intersection_game, x0, th, options=TIGHT)
    mh = multi_hypothesis_game(intersection_game, ego=0, num_hypotheses=3, branching_time=branching_time)
    P = mh.pack_parameters(th[:, None].repeat(1, 3, 1), torch.tensor([[0.2, 0.5, 0.3]]).repeat(6, 1))
    sol = solve(mh.game, mh.initial_states(x0), P, options=TIGHT)
    assert sol.converged.all()
    torch.testing.assert_close(mh.hypothesis_states(sol.states), base.states[:, None].expand(-1, 3, -1, -1), atol=1e-6, rtol=0)
    torch.testing.assert_close(mh.ego_controls(sol.controls), base.controls[:, :, :2], atol=1e-6, rtol=0)


# robot and human both close to the intersection: the human's goal matters to the robot
ENCOUNTER = torch.tensor([[0.15, -0.25, 0.15, math.pi / 2, -0.08, 0.1, 0.15, -math.pi / 2]])
LEFT, STRAIGHT = torch.tensor([0.15, 0.5, 0.45, -0.15]), torch.tensor([0.15, 0.5, -0.15, -0.45])


def test_robot_shares_its_plan_until_the_branching_time(intersection_game):
    hyps = torch.stack((LEFT, STRAIGHT))[None]
    for tb in (3, 15):
        mh = multi_hypothesis_game(intersection_game, 0, 2, tb)
        sol = solve(mh.game, mh.initial_states(ENCOUNTER), mh.pack_parameters(hyps, torch.full((1, 2), 0.5)))
        assert sol.converged.all()
        u = mh.hypothesis_controls(sol.controls)[..., :2]  # robot controls per hypothesis
        torch.testing.assert_close(u[:, 0, :tb], u[:, 1, :tb], atol=0, rtol=0)
        if tb < 15:
            assert (u[:, 0, tb:] - u[:, 1, tb:]).abs().max() > 1e-4  # it does branch afterwards
        human = mh.hypothesis_states(sol.states)[..., 4:6]
        assert (human[:, 0, -1] - human[:, 1, -1]).norm(dim=-1).min() > 0.05  # each hypothesis has its human


def test_belief_weights_move_the_plan_toward_the_likely_hypothesis(intersection_game):
    hyps = torch.stack((LEFT, STRAIGHT))[None]
    mh = multi_hypothesis_game(intersection_game, 0, 2)
    single = [solve(intersection_game, ENCOUNTER, hyps[:, k]).states[0, :, :4] for k in (0, 1)]
    assert (single[0] - single[1]).norm() > 1e-3  # the hypotheses call for different robot plans
    dist = []
    for w in (0.05, 0.5, 0.95):
        sol = solve(mh.game, mh.initial_states(ENCOUNTER), mh.pack_parameters(hyps, torch.tensor([[w, 1 - w]])))
        assert sol.converged.all()
        robot = mh.hypothesis_states(sol.states)[0, 0, :, :4]
        dist.append([(robot - single[k]).norm().item() for k in (0, 1)])
    # more weight on "left" brings the plan closer to the left-turn plan, and away from the other
    assert dist[0][0] > dist[1][0] > dist[2][0]
    assert dist[0][1] < dist[1][1] < dist[2][1]


def test_multi_hypothesis_input_checks(intersection_game):
    with pytest.raises(ValueError, match="branching_time"):
        multi_hypothesis_game(intersection_game, 0, 2, 0)
    with pytest.raises(ValueError, match="num_hypotheses"):
        multi_hypothesis_game(intersection_game, 0, 0)
    mh = multi_hypothesis_game(intersection_game, 0, 2)
    with pytest.raises(ValueError, match=r"thetas must have shape \(B, 2, 4\)"):
        mh.pack_parameters(torch.zeros(3, 3, 4), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="non-negative"):
        mh.pack_parameters(torch.zeros(1, 2, 4), torch.tensor([[-0.1, 1.1]]))
