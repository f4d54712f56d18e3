"""The hand-assembled game gradient and Newton matrix against autograd of the Lagrangians."""
import math

import torch
from bayes_inverse.solver import assembly, multi_hypothesis_game
from bayes_inverse.solver.newton import newton_matrix


def _reference(st, x0, th, U, lam, s):
    def lagrangians(Uf):
        ro = assembly.rollout(st, x0, Uf)
        z = assembly.stage_vector(st, ro)
        c, _ = assembly.constraint_values(st, z, th)
        out = []
        for pi, ps in enumerate(st.players):
            L = sum(pl.term.value(z[..., pl.inputs], th).sum(-1) for pl in ps.costs)
            for e in (e for e in st.constraints if pi in e.owners):
                sl = slice(e.offset, e.offset + e.term.size)
                L = L - (lam[..., sl] * c[..., sl]).sum((-1, -2))
            out.append(L)
        return out, c

    Ur = U.clone().requires_grad_()
    Ls, _ = lagrangians(Ur)
    G = torch.zeros_like(U)
    for pi, L in enumerate(Ls):
        (g,) = torch.autograd.grad(L.sum(), Ur, create_graph=True)
        G = G + g * (st.unknown_owner == pi)
    H = torch.stack([torch.autograd.grad(G[:, j].sum(), Ur, retain_graph=True)[0] for j in range(st.M)], 1)
    B = U.shape[0]
    A = torch.autograd.functional.jacobian(lambda u: lagrangians(u)[1].reshape(B, -1).sum(0), U).permute(1, 0, 2)
    own = torch.zeros(st.NC, st.M)
    for t in range(st.T):
        for e in st.constraints:
            rows = slice(t * st.nc_stage + e.offset, t * st.nc_stage + e.offset + e.term.size)
            own[rows] = torch.isin(st.unknown_owner, torch.tensor(e.owners)).to(own.dtype)
    D = (lam / s).reshape(B, -1)
    K = H + (A * own).transpose(1, 2) @ (D[..., None] * A)
    return G.detach(), K, A


def _assert_matches_autograd(game, x0, th, U):
    st = game.structure
    torch.manual_seed(0)
    B = U.shape[0]
    lam = torch.rand(B, st.T, st.nc_stage)
    s = torch.rand(B, st.T, st.nc_stage) + 0.1
    lin = assembly.evaluate(st, x0, th, U, lam, s)
    K = newton_matrix(st, lin)
    G_ref, K_ref, A = _reference(st, x0, th, U, lam, s)
    torch.testing.assert_close(lin.G, G_ref, atol=1e-12, rtol=1e-10)
    torch.testing.assert_close(K, K_ref, atol=1e-12, rtol=1e-10)
    dU = torch.randn(B, st.M)
    torch.testing.assert_close(assembly.constraint_jvp(st, lin, dU).reshape(B, -1), (A @ dU[..., None]).squeeze(-1))
    torch.testing.assert_close(assembly.constraint_jacobian(st, lin).reshape(B, st.NC, st.M), A, atol=1e-12, rtol=1e-10)
    rows = torch.stack([torch.randperm(st.NC)[:7] for _ in range(B)])  # a different row set per instance
    torch.testing.assert_close(assembly.constraint_jacobian(st, lin, rows=rows), A.gather(1, rows[..., None].expand(-1, -1, st.M)),
                               atol=1e-12, rtol=1e-10)


def test_intersection_near_collision(intersection_game):
    # both vehicles inside the collision hinge's range and turning: every term is active
    x0 = torch.tensor([[0.15, -0.12, 0.12, 1.4, -0.05, 0.05, 0.15, -1.2], [0.12, -0.3, 0.05, 1.7, -0.2, 0.3, 0.1, -1.57]])
    th = torch.tensor([[0.15, 0.5, 0.45, -0.15], [0.15, 0.5, -0.15, -0.45]])
    U = 0.05 * torch.randn(2, intersection_game.structure.M)
    _assert_matches_autograd(intersection_game, x0, th, U)


def test_multi_hypothesis_game_with_shared_controls(intersection_game):
    mh = multi_hypothesis_game(intersection_game, ego=0, num_hypotheses=2, branching_time=4)
    x0 = mh.initial_states(torch.tensor([[0.15, -0.3, 0.1, math.pi / 2, -0.08, 0.3, 0.1, -math.pi / 2]]))
    th = mh.pack_parameters(torch.tensor([[[0.15, 0.5, 0.45, -0.15], [0.15, 0.5, -0.15, -0.45]]]), torch.tensor([[0.3, 0.7]]))
    U = 0.05 * torch.randn(1, mh.game.structure.M)
    _assert_matches_autograd(mh.game, x0, th, U)


def test_every_scenario_game():
    # linear (double-integrator) and nonlinear bodies, 2 to 4 players: the same identities
    import numpy as np
    from bayes_inverse.envs.scenarios import SCENARIOS, make_scenario

    for name in sorted(SCENARIOS):
        sc = make_scenario(name)
        x0, theta, _ = sc.sample_episodes(np.random.default_rng(1), 2)
        torch.manual_seed(1)
        U = 0.05 * torch.randn(2, sc.game.structure.M)
        _assert_matches_autograd(sc.game, torch.as_tensor(x0), torch.as_tensor(theta), U)


def test_diagonal_blocks_without_state_rows_or_without_any_rows():
    # player 0's terms read its controls (and body 1's position), player 1's only body 0's
    # position: the diagonal block of body 0 has control rows and the dynamics curvature, that
    # of body 1 the curvature alone (no term of its player touches the body)
    from bayes_inverse.solver import (
        ControlEffort,
        KinematicBicycle,
        ParameterLayout,
        PlayerSpec,
        TrajectoryGame,
        goal_tracking,
    )

    game = TrajectoryGame.from_players(6, [
        PlayerSpec("a", KinematicBicycle(control_lower=(-1.0, -0.5), control_upper=(1.0, 0.5)),
                   (ControlEffort.of(0, 2), goal_tracking(1, (0, 1)))),
        PlayerSpec("b", KinematicBicycle(), (goal_tracking(0, (2, 3)),)),
    ], ParameterLayout.of(("goal", 2, "a"), ("goal", 2, "b")))
    torch.manual_seed(2)
    x0 = torch.tensor([[0.1, -0.3, 0.1, 1.5, -0.1, 0.3, 0.15, -1.6]], dtype=torch.float64)
    th = torch.tensor([[0.2, 0.4, -0.3, -0.2]], dtype=torch.float64)
    U = 0.3 * torch.randn(1, game.structure.M, dtype=torch.float64)
    _assert_matches_autograd(game, x0, th, U)
