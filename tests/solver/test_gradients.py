"""Implicit gradients of the equilibrium against finite differences."""
import torch
from bayes_inverse.solver import SolverOptions, solve

TIGHT = SolverOptions(tol=1e-11, max_iter=80)


def _states(game):
    def f(theta, x0):
        sol = solve(game, x0, theta, options=TIGHT)
        assert sol.converged.all()
        return sol.states[:, 1:]

    return f


def test_gradcheck_theta_and_x0_free_interaction(intersection_game, instances):
    x0, th = instances(2, seed=11)
    th = th.clone().requires_grad_()
    x0 = x0.clone().requires_grad_()
    assert torch.autograd.gradcheck(_states(intersection_game), (th, x0), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_gradcheck_mid_episode_with_active_collision_cost(intersection_game, mid_episode):
    x0, th = mid_episode
    # pick the states with the closest encounter: the hinge and the lane constraints act there
    d = (x0[:, :2] - x0[:, 4:6]).norm(dim=-1)
    i = d.argsort()[:2]
    th = th[i].clone().requires_grad_()
    x0 = x0[i].clone().requires_grad_()
    assert torch.autograd.gradcheck(_states(intersection_game), (th, x0), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_unconverged_instances_get_zero_gradient(intersection_game, instances):
    x0, th = instances(3, seed=12)
    th = th.clone().requires_grad_()
    sol = solve(intersection_game, x0, th, options=SolverOptions(max_iter=1, retry=False))
    assert not sol.converged.any()
    sol.states.sum().backward()
    # only the direct dependence of the states' rollout on x0 remains; theta sees nothing
    assert th.grad.abs().max() == 0


def test_gradients_flow_to_float32_inputs(intersection_game, instances):
    x0, th = instances(2, seed=13)
    th = th.float().requires_grad_()
    sol = solve(intersection_game, x0.float(), th)
    sol.states[:, -1, 4:6].sum().backward()
    assert th.grad.dtype == torch.float32 and torch.isfinite(th.grad).all() and th.grad[:, 2:].abs().sum() > 0
