"""Hard instances converge: 11 cold 4-player solves from closed-loop states on which the
first attempt of the plain predictor-corrector failed (2 of them failed the old monotone retry
too). The damped first attempt and the retry chain (``SolverOptions.retries``) solve all."""
from pathlib import Path

import numpy as np
import pytest
import torch
from bayes_inverse.envs.scenarios import make_scenario
from bayes_inverse.solver import Attempt, SolverOptions, Status, solve

HARD = Path(__file__).parent / "data" / "hard_intersection4.npz"


def test_hard_four_player_instances_converge():
    sc = make_scenario("intersection4")
    data = np.load(HARD)
    x0, theta = torch.as_tensor(data["x0"]), torch.as_tensor(data["theta"])
    sol = solve(sc.game, x0, theta)
    assert sol.converged.all(), sol.status_counts()
    assert (sol.residual <= 1e-6).all()
    assert int((sol.status == Status.CONVERGED).sum()) >= 5  # the damped first attempt alone


def test_retry_chain_settings_are_validated():
    with pytest.raises(ValueError, match="barrier must be"):
        Attempt("newton")
    with pytest.raises(ValueError, match="mu_init > 0"):
        Attempt(mu_init=0.0)
    opts = SolverOptions(retries=(Attempt("monotone", 1.0, 5),))
    assert opts.retries[0].max_iter == 5
