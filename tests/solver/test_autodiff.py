"""Automatic terms and models (``solver/autodiff.py``) and the derivative checker.

- every hand-written term and model of the shipped scenarios agrees with autodiff
  (``check_derivatives``), and the checker flags a term whose gradient is off by 1 %;
- automatic versions of hand-written terms give the same derivatives;
- the intersection game rebuilt from automatic terms and dynamics solves to the same
  equilibrium, with the same implicit gradients, as the hand-written one, also as the
  multi-hypothesis game of B-PinE (re-targeted copies of the automatic terms).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from bayes_inverse.envs.scenarios import SCENARIOS, make_scenario
from bayes_inverse.solver import (
    AutoConstraint,
    AutoCost,
    AutoDynamics,
    KinematicBicycle,
    Tracking,
    check_derivatives,
    multi_hypothesis_game,
    solve,
    xs,
)
from bayes_inverse.solver.autodiff import automatic, automatic_dynamics, automatic_game
from bayes_inverse.solver.constraints import Linear


def _terms(game):
    costs = [t for p in game.players for t in p.costs]
    cons = [c for b in game.bodies for c in b.constraints] + list(game.shared_constraints)
    return costs, cons


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_hand_written_derivatives_agree_with_autodiff(name):
    game = make_scenario(name).game
    costs, cons = _terms(game)
    for term in costs + cons:
        r = check_derivatives(term, theta_dim=game.param_dim, batch=32)
        assert r.ok, (type(term).__name__, r.errors, r.scales)
    for body in game.bodies:
        r = check_derivatives(body.dynamics, batch=32)
        assert r.ok, (type(body.dynamics).__name__, r.errors)


@dataclasses.dataclass(frozen=True)
class _OffTracking(Tracking):
    def _raw(self, y, theta):
        v, g, H = super()._raw(y, theta)
        return v, 1.01 * g, H


def test_the_checker_flags_a_wrong_gradient():
    term = _OffTracking(vars=xs(0, 0, 1), target=(0, 1))
    r = check_derivatives(term, theta_dim=2)
    assert not r.ok
    assert r.errors["gradient"] == pytest.approx(0.01 * r.scales["gradient"], rel=1e-6)
    assert r.errors["hessian"] < 1e-12
    with pytest.raises(ValueError, match="CostTerm, ConstraintTerm or Dynamics"):
        check_derivatives(object())


def test_automatic_terms_give_the_hand_written_derivatives():
    sc = make_scenario("intersection")
    game = sc.game
    costs, cons = _terms(game)
    g = torch.Generator().manual_seed(1)
    theta = torch.rand(8, game.param_dim, generator=g) + 0.5
    for term in costs + [c for c in cons if not isinstance(c, Linear)]:
        y = torch.randn(8, 3, len(term.inputs()), generator=g)
        auto = automatic(term, game.param_dim)
        if hasattr(term, "derivatives"):
            for a, b in zip(term.derivatives(y, theta), auto.derivatives(y, theta)):
                torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
        else:
            lam = torch.rand(8, 3, term.size, generator=g)
            for a, b in zip(term.evaluate(y, theta), auto.evaluate(y, theta)):
                torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
            torch.testing.assert_close(term.contract_hessian(y, theta, lam), auto.contract_hessian(y, theta, lam),
                                       rtol=1e-10, atol=1e-12)
        assert check_derivatives(auto, theta_dim=game.param_dim).ok
    bike = KinematicBicycle(control_lower=(-1, -0.5), control_upper=(1, 0.5))
    auto = automatic_dynamics(bike)
    x, u = torch.randn(2, 5, 4, generator=g), 0.3 * torch.randn(2, 5, 2, generator=g)
    for a, b in zip(bike.jacobians(x, u), auto.jacobians(x, u)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    p = torch.randn(2, 5, 4, generator=g)
    H = auto.contract_hessian(x, u, p)[..., 2:, 2:]  # the bicycle is linear in (px, py)
    torch.testing.assert_close(bike.contract_hessian(x, u, p), H, rtol=1e-10, atol=1e-12)
    assert check_derivatives(auto).ok


def test_a_game_of_automatic_terms_solves_like_the_hand_written_one():
    sc = make_scenario("intersection")
    game, auto = sc.game, automatic_game(sc.game)
    rng = np.random.default_rng(4)
    x0 = torch.as_tensor(sc.sample_initial_states(rng, 6))
    theta = torch.as_tensor(sc.sample_parameters(rng, 6)[0]).requires_grad_()
    ref, out = solve(game, x0, theta), solve(auto, x0, theta)
    assert ref.converged.all() and out.converged.all()
    torch.testing.assert_close(out.states, ref.states, rtol=0, atol=1e-8)
    assert torch.equal(out.iterations, ref.iterations)
    (g_ref,) = torch.autograd.grad(ref.states[:, -1, :2].sum(), theta)
    (g_out,) = torch.autograd.grad(out.states[:, -1, :2].sum(), theta)
    torch.testing.assert_close(g_out, g_ref, rtol=1e-6, atol=1e-8)
    # re-targeted copies of the automatic terms: the multi-hypothesis game of B-PinE
    hyps = torch.stack((theta.detach(), theta.detach().flip(0)), 1)
    weights = torch.full((6, 2), 0.5)
    a, b = (multi_hypothesis_game(g, sc.robot, 2, 5) for g in (game, auto))
    sa = solve(a.game, a.initial_states(x0), a.pack_parameters(hyps, weights))
    sb = solve(b.game, b.initial_states(x0), b.pack_parameters(hyps, weights))
    assert sa.converged.all() and sb.converged.all()
    torch.testing.assert_close(sb.states, sa.states, rtol=0, atol=1e-8)


def test_automatic_terms_reject_bad_input():
    with pytest.raises(ValueError, match="callable"):
        AutoCost(fn=None, vars=xs(0, 0))
    with pytest.raises(ValueError, match="input variable"):
        AutoCost(fn=lambda y, p: y.sum(), vars=())
    with pytest.raises(ValueError, match="dim >= 1"):
        AutoConstraint(fn=lambda y, p: y, vars=xs(0, 0), dim=0)
    with pytest.raises(ValueError, match="state_names"):
        AutoDynamics(lambda x, u: x, 2, 1, state_names=("a",))
