"""Implicit gradients of the equilibrium against finite differences."""
import pytest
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


@pytest.mark.parametrize("bucket_rows", [8, 0], ids=["buckets", "one-system"])
def test_bucketed_bordered_solve_matches_each_instance_alone(bucket_rows, monkeypatch):
    """The backward's bordered systems, padded per bucket of active counts (or all to the
    batch's largest count), give each instance the solution of its own unpadded system."""
    from bayes_inverse.solver import implicit
    from bayes_inverse.solver.implicit import _bordered_adjoint_solve

    monkeypatch.setattr(implicit, "BUCKET_ROWS", bucket_rows)
    BUCKET_ROWS = 8  # the counts below span several buckets of 8
    gen = torch.Generator().manual_seed(0)
    B, M, nE = 7, 40, 3 * BUCKET_ROWS + 2  # fewer active rows than unknowns, as at a solution
    counts = torch.tensor([0, 1, BUCKET_ROWS, BUCKET_ROWS + 1, 2 * BUCKET_ROWS + 3, nE, 5])
    K = torch.randn(B, M, M, generator=gen) + 4 * torch.eye(M)
    AE = torch.randn(B, nE, M, generator=gen) * (torch.arange(nE)[None, :, None] < counts[:, None, None])
    E = torch.where(torch.arange(nE)[None] < counts[:, None], torch.rand(B, nE, generator=gen) * 1e-7, torch.ones(B, nE))
    g = torch.randn(B, M, generator=gen)
    w, solved = _bordered_adjoint_solve(K, AE, E, g, counts)
    assert solved.all() and w.shape == (B, M + nE)
    for b in range(B):
        n = int(counts[b])
        J = torch.cat((torch.cat((K[b], -AE[b, :n].T), 1), torch.cat((AE[b, :n], torch.diag(E[b, :n])), 1)), 0)
        want = torch.linalg.solve(J.T, torch.cat((g[b], torch.zeros(n))))
        torch.testing.assert_close(w[b, :M + n], want, atol=1e-10, rtol=1e-8)
        assert (w[b, M + n:] == 0).all()


def test_a_non_finite_bordered_system_is_reported_and_leaves_the_others_alone():
    """An instance whose backward system holds NaN or inf (its solve diverged) is reported as
    not solved, and the batch's other instances get their own solutions: LAPACK can return
    invalid pivots for such a system, which must not make the whole batch raise."""
    from bayes_inverse.solver.implicit import _bordered_adjoint_solve

    gen = torch.Generator().manual_seed(1)
    B, M, nE = 4, 200, 3  # large enough for the blocked factorization
    counts = torch.tensor([0, 2, 3, 1])
    K = torch.randn(B, M, M, generator=gen, dtype=torch.float64) + 4 * torch.eye(M, dtype=torch.float64)
    AE = torch.randn(B, nE, M, generator=gen, dtype=torch.float64) * (torch.arange(nE)[None, :, None] < counts[:, None, None])
    E = torch.ones(B, nE, dtype=torch.float64)
    g = torch.randn(B, M, generator=gen, dtype=torch.float64)
    alone = [_bordered_adjoint_solve(K[b:b + 1], AE[b:b + 1], E[b:b + 1], g[b:b + 1], counts[b:b + 1])[0] for b in (0, 2)]
    K[1, :, 0] = float("nan")
    K[3, 5, 7] = float("inf")
    w, solved = _bordered_adjoint_solve(K, AE, E, g, counts)
    assert solved.tolist() == [True, False, True, False]
    torch.testing.assert_close(w[0, :M], alone[0][0, :M])
    torch.testing.assert_close(w[2], alone[1][0])


def test_gradients_alone_and_batched_with_mixed_active_counts(intersection_game, mid_episode, instances):
    """An instance's implicit gradient does not depend on the active constraints of the
    others in its batch (the bordered systems are bucketed by active count)."""
    from bayes_inverse.solver.implicit import CONDENSE_BELOW

    xm, thm = mid_episode
    xi, thi = instances(4, seed=21)
    x0, th = torch.cat((xm, xi)), torch.cat((thm, thi))
    sol = solve(intersection_game, x0, th)
    counts = (sol.multipliers.reshape(len(x0), -1) > CONDENSE_BELOW * sol.slacks.reshape(len(x0), -1)).sum(-1)
    assert len(set((counts // 8).tolist())) >= 2  # several buckets are exercised

    def grad(rows):
        t = th[rows].clone().requires_grad_()
        out = solve(intersection_game, x0[rows], t).states[:, -1, :2].sum()
        return torch.autograd.grad(out, t)[0]

    full = grad(list(range(len(x0))))
    for i in range(len(x0)):
        torch.testing.assert_close(full[i], grad([i])[0], atol=1e-8, rtol=1e-6)
