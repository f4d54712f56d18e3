"""Gradient descent through the solver recovers a hidden goal (the MLE inverse game)."""
import math

import torch
from bayes_inverse.solver import solve


def test_recover_human_goal_from_an_informative_window(intersection_game):
    # humans close enough to their goals that the observed plan shows where they stop
    x0 = torch.tensor([
        [0.15, -0.9, 0.0, math.pi / 2, 0.25, -0.15, 0.1, 0.0],  # after a left turn, heading east
        [0.15, -0.9, 0.0, math.pi / 2, -0.15, -0.25, 0.1, -math.pi / 2],  # going straight south
    ])
    th_true = torch.tensor([[0.15, 0.5, 0.45, -0.15], [0.15, 0.5, -0.15, -0.45]])
    observed = solve(intersection_game, x0, th_true).states[:, 1:, 4:6]
    goal = (th_true[:, 2:] + torch.tensor([[-0.1, 0.08], [0.08, 0.1]])).requires_grad_()
    opt = torch.optim.Adam([goal], lr=0.01)
    for _ in range(150):
        sol = solve(intersection_game, x0, torch.cat((th_true[:, :2], goal), 1))
        assert sol.converged.all()
        loss = ((sol.states[:, 1:, 4:6] - observed) ** 2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    err = (goal.detach() - th_true[:, 2:]).norm(dim=-1)
    assert (err < 0.01).all(), err
