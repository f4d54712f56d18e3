"""Solutions are feasible open-loop Nash equilibria; batching, warm starts and LQ games."""
import numpy as np
import scipy.optimize
import torch
from bayes_inverse.solver import (
    ControlEffort,
    DoubleIntegrator,
    ParameterLayout,
    PlayerSpec,
    RelativeTracking,
    SolverOptions,
    Status,
    TrajectoryGame,
    assembly,
    constraint_values,
    goal_tracking,
    player_costs,
    shift_warm_start,
    solve,
    xs,
)

TIGHT = SolverOptions(tol=1e-9)


def test_cold_solves_converge_and_are_feasible(intersection_game, instances):
    x0, th = instances(64, seed=1)
    sol = solve(intersection_game, x0, th)
    assert sol.converged.all(), sol.status_counts()
    assert (sol.residual <= 1e-6).all()
    # the states are the dynamics' rollout of the controls
    dyn = intersection_game.dynamics
    torch.testing.assert_close(sol.states[:, 1:], dyn.step(sol.states[:, :-1], sol.controls))
    c = constraint_values(intersection_game, x0, th, sol.unknowns)
    assert c.min() >= -1e-6
    v = sol.states[:, 1:, [2, 6]]
    assert v.abs().max() <= 0.2 + 1e-6
    assert sol.controls[..., [0, 2]].abs().max() <= 0.12 + 1e-6


def _best_response_gain(game, x0, th, U, player):
    """How much ``player`` lowers its cost by re-optimizing its own controls (SciPy SLSQP)."""
    st = game.structure
    own = (st.unknown_owner == player).nonzero().flatten()
    owned_rows = [e for e in st.constraints if player in e.owners]

    def full(u_own):
        Uf = U.clone()
        Uf[0, own] = torch.as_tensor(u_own)
        return Uf

    def cost(u):
        uu = torch.tensor(u, requires_grad=True)
        Uf = U.clone().index_put((torch.zeros_like(own), own), uu)
        J = assembly.player_costs(st, x0, th, Uf)[0, player]
        (g,) = torch.autograd.grad(J, uu)
        return J.item(), g.numpy()

    def cons(u):
        ro = assembly.rollout(st, x0, full(u))
        c, _ = assembly.constraint_values(st, assembly.stage_vector(st, ro), th)
        return torch.cat([c[0, :, e.offset : e.offset + e.term.size].reshape(-1) for e in owned_rows]).numpy()

    u0 = U[0, own].numpy()
    res = scipy.optimize.minimize(cost, u0, jac=True, method="SLSQP", constraints=[{"type": "ineq", "fun": cons}],
                                  options={"maxiter": 500, "ftol": 1e-12})
    assert cons(res.x).min() >= -1e-6
    return cost(u0)[0] - res.fun


def test_no_player_gains_by_a_unilateral_deviation(intersection_game, instances, mid_episode):
    x0, th = instances(2, seed=2)
    xm, thm = mid_episode
    x0, th = torch.cat((x0, xm[[0, 9]])), torch.cat((th, thm[[0, 9]]))
    sol = solve(intersection_game, x0, th, options=TIGHT)
    assert sol.converged.all()
    for b in range(x0.shape[0]):
        for player in (0, 1):
            gain = _best_response_gain(intersection_game, x0[b : b + 1], th[b : b + 1], sol.unknowns[b : b + 1], player)
            assert gain <= 1e-6, f"instance {b}: player {player} gains {gain:.2e} by deviating"


def test_batch_equals_instances_solved_alone(intersection_game, instances, mid_episode):
    x0, th = instances(4, seed=4)
    x0, th = torch.cat((x0, mid_episode[0][:4])), torch.cat((th, mid_episode[1][:4]))
    batch = solve(intersection_game, x0, th, options=TIGHT)
    for b in range(x0.shape[0]):
        alone = solve(intersection_game, x0[b : b + 1], th[b : b + 1], options=TIGHT)
        torch.testing.assert_close(alone.states[0], batch.states[b], atol=1e-7, rtol=0)
        assert alone.iterations[0] == batch.iterations[b]


def test_warm_start_from_the_shifted_solution_converges_faster(intersection_game, instances):
    x0, th = instances(32, seed=5)
    sol = solve(intersection_game, x0, th)
    x1 = sol.states[:, 1]
    cold = solve(intersection_game, x1, th, options=TIGHT)
    warm = solve(intersection_game, x1, th, warm_start=shift_warm_start(intersection_game, sol), options=TIGHT)
    assert warm.converged.all() and cold.converged.all()
    assert warm.iterations.float().mean() < cold.iterations.float().mean()
    torch.testing.assert_close(warm.states, cold.states, atol=1e-5, rtol=0)


def test_mid_episode_solves_converge(intersection_game, mid_episode):
    sol = solve(intersection_game, *mid_episode)
    assert sol.converged.all(), sol.status_counts()


def test_failed_instances_are_reported_not_raised(intersection_game, instances):
    x0, th = instances(8, seed=6)
    sol = solve(intersection_game, x0, th, options=SolverOptions(max_iter=2, retry=False))
    assert (sol.status == Status.MAX_ITERATIONS).all() and not sol.converged.any()
    assert torch.isfinite(sol.states).all()
    # the same batch with enough iterations converges: one bad instance never spoils the rest
    assert solve(intersection_game, x0, th).converged.all()


def _lq_game(T=8, dt=0.2):
    """Two planar double integrators tracking goals and keeping a relative offset (no constraints)."""
    dyn = DoubleIntegrator(dim=2, dt=dt)
    layout = ParameterLayout.of(("goal", 2, "a"), ("goal", 2, "b"), ("offset", 2))
    a = PlayerSpec("a", dyn, (goal_tracking(0, (0, 1)), ControlEffort.of(0, 2, 0.3),
                               RelativeTracking(0.5, a=xs(0, 0, 1), b=xs(1, 0, 1), offset=(4, 5))))
    b = PlayerSpec("b", dyn, (goal_tracking(1, (2, 3), weight=2.0), ControlEffort.of(1, 2, 0.1)))
    return TrajectoryGame.from_players(T, (a, b), layout), dyn, T


def test_lq_game_matches_its_closed_form():
    game, dyn, T = _lq_game()
    x0 = torch.tensor([[0.0, 0.0, 1.0, 0.0, 2.0, 1.0, 0.0, -0.5]])
    th = torch.tensor([[3.0, 1.0, -1.0, 2.0, 0.5, 0.5]])
    sol = solve(game, x0, th)
    assert sol.converged.all()
    # closed form: positions are affine in the stacked controls, p_t = P_t x0 + sum_s Gam_ts u_s
    A, Bm = dyn.A.numpy(), dyn.B.numpy()
    n, m = 4, 2
    Phi = [np.linalg.matrix_power(A, t) for t in range(T + 1)]
    Gam = np.zeros((T, n, T * m))  # x_{t+1} = Phi_{t+1} x0 + Gam_t U
    for t in range(T):
        for s in range(t + 1):
            Gam[t][:, s * m : (s + 1) * m] = Phi[t - s] @ Bm
    Psel = np.eye(n)[:2]
    xa, xb = x0[0, :4].numpy(), x0[0, 4:].numpy()
    ga, gb, off = th[0, :2].numpy(), th[0, 2:4].numpy(), th[0, 4:].numpy()
    # stationarity of J_a in U_a and of J_b in U_b: a linear system in (U_a, U_b)
    N = 2 * T * m
    Mx, rhs = np.zeros((N, N)), np.zeros(N)
    ia, ib = slice(0, T * m), slice(T * m, N)
    for t in range(T):
        Pa, Pb = Psel @ Gam[t], Psel @ Gam[t]
        pa0, pb0 = Psel @ Phi[t + 1] @ xa, Psel @ Phi[t + 1] @ xb
        # J_a: ||pa - ga||^2 + 0.5 ||pa - pb - off||^2
        Mx[ia, ia] += 2 * Pa.T @ Pa + 2 * 0.5 * Pa.T @ Pa
        Mx[ia, ib] += -2 * 0.5 * Pa.T @ Pb
        rhs[ia] -= 2 * Pa.T @ (pa0 - ga) + 2 * 0.5 * Pa.T @ (pa0 - pb0 - off)
        # J_b: 2 ||pb - gb||^2
        Mx[ib, ib] += 4 * Pb.T @ Pb
        rhs[ib] -= 4 * Pb.T @ (pb0 - gb)
    Mx[ia, ia] += 2 * 0.3 * np.eye(T * m)
    Mx[ib, ib] += 2 * 0.1 * np.eye(T * m)
    U = np.linalg.solve(Mx, rhs)
    np.testing.assert_allclose(sol.unknowns[0].numpy(), U, atol=1e-8)
    assert sol.iterations[0] <= 2  # a linear game is one Newton step


def test_player_costs_are_the_sum_of_stage_costs(intersection_game, instances):
    x0, th = instances(3, seed=7)
    sol = solve(intersection_game, x0, th)
    J = player_costs(intersection_game, x0, th, sol.unknowns)
    Jt = player_costs(intersection_game, x0, th, sol.unknowns, per_stage=True)
    assert J.shape == (3, 2) and Jt.shape == (3, 15, 2)
    torch.testing.assert_close(J, Jt.sum(1))
    p, g = sol.states[0, 1:, 4:6], th[0, 2:]
    u = sol.controls[0, :, 2:]
    d = torch.sqrt(((sol.states[0, 1:, :2] - p) ** 2).sum(-1) + 1e-4)
    ref = ((p - g) ** 2).sum() + 0.1 * (u**2).sum() + 400 * torch.clamp(0.1825 - d, min=0).pow(3).sum()
    torch.testing.assert_close(J[0, 1], ref)


def test_a_game_with_another_horizon_is_made_once_and_is_the_same_game_longer(intersection_game):
    g20 = intersection_game.with_horizon(20)
    assert g20 is intersection_game.with_horizon(20) and intersection_game.with_horizon(intersection_game.horizon) is intersection_game
    assert g20.horizon == 20 and g20.players == intersection_game.players and g20.bodies == intersection_game.bodies
    assert g20.structure.M == intersection_game.structure.M // intersection_game.horizon * 20
