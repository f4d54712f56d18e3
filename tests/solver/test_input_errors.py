import math

import pytest
import torch
from bayes_inverse.solver import (
    KinematicBicycle,
    ParameterLayout,
    PlayerSpec,
    SolverOptions,
    TrajectoryGame,
    WarmStart,
    goal_tracking,
    solve,
)


def _x0_theta(B=2):
    x0 = torch.tensor([[0.15, -0.9, 0.0, math.pi / 2, -0.08, 0.8, 0.0, -math.pi / 2]]).repeat(B, 1)
    return x0, torch.tensor([[0.15, 0.5, 0.45, -0.15]]).repeat(B, 1)


def test_wrong_theta_shape(intersection_game):
    x0, th = _x0_theta()
    with pytest.raises(ValueError, match=r"theta must have shape \(B, 4\), got \(2, 3\)"):
        solve(intersection_game, x0, th[:, :3])
    with pytest.raises(ValueError, match="batch size 1 but the initial states have 2"):
        solve(intersection_game, x0, th[:1])


def test_nan_initial_state_and_theta(intersection_game):
    x0, th = _x0_theta()
    x0[1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"x0 contains NaN or inf in batch entries \[1\]"):
        solve(intersection_game, x0, th)
    x0, th = _x0_theta()
    th[0, 0] = float("inf")
    with pytest.raises(ValueError, match=r"theta contains NaN or inf in batch entries \[0\]"):
        solve(intersection_game, x0, th)


def test_mismatched_dimensions(intersection_game):
    x0, th = _x0_theta()
    with pytest.raises(ValueError, match=r"x0 must have shape \(B, 8\)"):
        solve(intersection_game, x0[:, :6], th)
    with pytest.raises(ValueError, match=r"warm start U must have shape \(2, 60\)"):
        solve(intersection_game, x0, th, warm_start=WarmStart(torch.zeros(2, 59)))


def test_bad_game_descriptions():
    dyn = KinematicBicycle()
    layout = ParameterLayout.of(("goal", 2))
    with pytest.raises(ValueError, match=r"reads theta entries \[2, 3\], but theta has 2"):
        TrajectoryGame.from_players(5, [PlayerSpec("a", dyn, (goal_tracking(0, (2, 3)),))], layout)
    with pytest.raises(ValueError, match="reads body 1, but the game has 1 bodies"):
        TrajectoryGame.from_players(5, [PlayerSpec("a", dyn, (goal_tracking(1, (0, 1)),))], layout)
    with pytest.raises(ValueError, match=r"reads x\[5\] of body 0, which has 4 entries"):
        TrajectoryGame.from_players(5, [PlayerSpec("a", dyn, (goal_tracking(0, (0, 1), position=(0, 5)),))], layout)
    with pytest.raises(ValueError, match="horizon must be a positive int"):
        TrajectoryGame.from_players(0, [PlayerSpec("a", dyn, (goal_tracking(0, (0, 1)),))], layout)


def test_options_reject_unknown_and_invalid_values():
    with pytest.raises(ValueError, match="unknown solver options"):
        SolverOptions().replace(tolerance=1e-3)
    with pytest.raises(ValueError, match="barrier must be"):
        SolverOptions(barrier="fast")
