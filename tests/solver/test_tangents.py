"""Forward-mode implicit derivatives (``solution_tangents`` / ``solution_jacobian``): against
central finite differences of the solve, and against the reverse mode (``J^T v``)."""
import pytest
import torch
from bayes_inverse.solver import SolverOptions, solve
from bayes_inverse.solver.implicit import solution_jacobian, solution_tangents

TIGHT = SolverOptions(tol=1e-11, max_iter=80)


def _fd_states(game, x0, theta, dtheta=None, dx0=None, h=1e-6):
    """Central difference of the equilibrium's states along one direction, warm-started from
    the solution at the centre so both sides stay on its branch."""
    centre = solve(game, x0, theta, options=TIGHT)
    dtheta = torch.zeros_like(theta) if dtheta is None else dtheta
    dx0 = torch.zeros_like(x0) if dx0 is None else dx0
    plus = solve(game, x0 + h * dx0, theta + h * dtheta, warm_start=centre, options=TIGHT)
    minus = solve(game, x0 - h * dx0, theta - h * dtheta, warm_start=centre, options=TIGHT)
    assert plus.converged.all() and minus.converged.all()
    return (plus.states - minus.states) / (2 * h)


def test_the_jacobian_matches_finite_differences(intersection_game, instances, mid_episode):
    x0a, tha = instances(2, seed=11)
    x0b, thb = mid_episode
    d = (x0b[:, :2] - x0b[:, 4:6]).norm(dim=-1)
    i = d.argsort()[:2]  # the closest encounters: the collision hinge and the lanes act there
    x0, theta = torch.cat((x0a, x0b[i])), torch.cat((tha, thb[i]))
    sol = solve(intersection_game, x0, theta, options=TIGHT)
    assert sol.converged.all()
    jac = solution_jacobian(intersection_game, x0, theta, sol)
    assert jac.valid.all() and jac.states.shape == (4, intersection_game.structure.T + 1, 8, theta.shape[1])
    for c in range(theta.shape[1]):
        e = torch.zeros_like(theta)
        e[:, c] = 1.0
        fd = _fd_states(intersection_game, x0, theta, dtheta=e)
        torch.testing.assert_close(jac.states[..., c], fd, atol=1e-7, rtol=1e-5)
    assert jac.states[:, 0].abs().max() == 0  # the initial state does not depend on theta


def test_tangents_along_x0_and_theta_together_match_finite_differences(intersection_game, instances):
    x0, theta = instances(3, seed=5)
    sol = solve(intersection_game, x0, theta, options=TIGHT)
    gen = torch.Generator().manual_seed(0)
    dth = torch.randn(theta.shape, generator=gen, dtype=torch.float64)
    dx = torch.randn(x0.shape, generator=gen, dtype=torch.float64) * 0.1
    tan = solution_tangents(intersection_game, x0, theta, sol, dtheta=dth, dx0=dx)
    fd = _fd_states(intersection_game, x0, theta, dtheta=dth, dx0=dx)
    torch.testing.assert_close(tan.states[..., 0], fd, atol=1e-7, rtol=1e-5)
    torch.testing.assert_close(tan.states[:, 0, :, 0], dx)


def test_forward_and_reverse_modes_agree(intersection_game, mid_episode):
    """``w . (J v) == (J^T w) . v`` for random ``w`` and ``v``: the forward mode against the
    reverse mode (autograd through ``solve``) on the same solutions, to rounding."""
    x0, theta = mid_episode
    gen = torch.Generator().manual_seed(1)
    th = theta.clone().requires_grad_()
    xx = x0.clone().requires_grad_()
    sol = solve(intersection_game, xx, th)
    w = torch.randn(sol.states.shape, generator=gen, dtype=torch.float64)
    gth, gx = torch.autograd.grad((w * sol.states).sum(), (th, xx))
    v_th = torch.randn(theta.shape + (3,), generator=gen, dtype=torch.float64)
    v_x = torch.randn(x0.shape + (3,), generator=gen, dtype=torch.float64)
    tan = solution_tangents(intersection_game, x0, theta, sol, dtheta=v_th, dx0=v_x)
    assert tan.valid.all() == sol.converged.all()
    ok = tan.valid
    forward = (w[ok][..., None] * tan.states[ok]).flatten(1, -2).sum(1)  # (b, 3)
    reverse = (gth[ok][..., None] * v_th[ok]).sum(1) + (gx[ok][..., None] * v_x[ok]).sum(1)
    torch.testing.assert_close(forward, reverse, atol=1e-8, rtol=1e-7)


def test_an_instance_gets_the_same_tangents_alone_and_batched(intersection_game, mid_episode):
    x0, theta = mid_episode
    sol = solve(intersection_game, x0, theta)
    jac = solution_jacobian(intersection_game, x0, theta, sol, columns=[2, 3])
    i = 5
    alone = solve(intersection_game, x0[i:i + 1], theta[i:i + 1])
    one = solution_jacobian(intersection_game, x0[i:i + 1], theta[i:i + 1], alone, columns=[2, 3])
    torch.testing.assert_close(one.states[0], jac.states[i], atol=1e-9, rtol=1e-7)


def test_unconverged_instances_get_zero_tangents_and_bad_directions_raise(intersection_game, instances):
    x0, theta = instances(2, seed=12)
    sol = solve(intersection_game, x0, theta, options=SolverOptions(max_iter=1, retry=False))
    jac = solution_jacobian(intersection_game, x0, theta, sol)
    assert not jac.valid.any() and jac.unknowns.abs().max() == 0
    with pytest.raises(ValueError, match="dtheta or dx0"):
        solution_tangents(intersection_game, x0, theta, sol)
    with pytest.raises(ValueError, match="dtheta must have shape"):
        solution_tangents(intersection_game, x0, theta, sol, dtheta=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="same number of directions"):
        solution_tangents(intersection_game, x0, theta, sol, dtheta=torch.zeros(2, 4, 2), dx0=torch.zeros(2, 8, 3))
    with pytest.raises(ValueError, match="columns"):
        solution_jacobian(intersection_game, x0, theta, sol, columns=[7])
