"""Batched primal-dual interior-point solver for open-loop generalized Nash equilibria.

The KKT (mixed complementarity) conditions of the game over the free controls ``U``::

    G(U, lam) = 0,   c(U) - s = 0,   s * lam = mu -> 0,   s, lam > 0

are solved by Newton's method with the slacks and multipliers eliminated diagonally
(``D = lam / s``, ``r_p = c - s``)::

    (dG/dU + A^T D A) dU = -G + A^T rho,       rho = (mu - s lam - lam r_p - corr) / s
    ds = r_p + A dU,     dlam = rho - D A dU

followed by a fraction-to-the-boundary step (same length for all variables, per instance).
With ``barrier="mehrotra"`` each iteration first takes an affine (mu = 0) predictor, sets the
target ``mu = sigma * mean(s lam)`` with ``sigma = (mu_aff / mu)^3``, and corrects with
``corr = ds_aff * dlam_aff``; both solves reuse one LU factorization.

Batching: all B games of one structure iterate together; an instance that meets the
tolerance leaves the active set, so finished instances stop costing time. Failures are per
instance: NaN/inf iterates or singular Newton matrices (after a diagonal regularization) mark
the instance failed, the iteration limit marks it unconverged; every unconverged instance is
retried once from a cold start with a larger initial barrier (``retry``). The outcome is in
``GameSolution.status``; nothing is raised for a failed instance.

All computation is float64 on the device of ``x0``.
"""
from __future__ import annotations

import torch

from . import assembly
from .game import TrajectoryGame
from .implicit import attach_implicit_gradients
from .parameters import check_theta
from .result import GameSolution, SolverOptions, Status, WarmStart

Tensor = torch.Tensor

DEFAULT_OPTIONS = SolverOptions()


def check_inputs(game: TrajectoryGame, x0: Tensor, theta: Tensor) -> None:
    n = game.structure.state_dim
    if not isinstance(x0, torch.Tensor):
        raise ValueError(f"x0 must be a torch.Tensor of shape (B, {n}), got {type(x0).__name__}")
    if x0.ndim != 2 or x0.shape[1] != n:
        raise ValueError(f"x0 must have shape (B, {n}) (joint initial states), got {tuple(x0.shape)}")
    if not torch.isfinite(x0).all():
        bad = (~torch.isfinite(x0)).any(-1).nonzero().flatten().tolist()
        raise ValueError(f"x0 contains NaN or inf in batch entries {bad[:10]}")
    check_theta(theta, game.param_dim, x0.shape[0])


def solve(
    game: TrajectoryGame,
    x0: Tensor,
    theta: Tensor,
    warm_start: WarmStart | GameSolution | None = None,
    options: SolverOptions | None = None,
) -> GameSolution:
    """Solve B games of one structure.

    Args:
        game: the game structure.
        x0: ``(B, n_total)`` joint initial states.
        theta: ``(B, p)`` parameters in the layout ``game.parameters``.
        warm_start: an initial iterate (e.g. ``shift_warm_start(game, previous)``); cold start
            (zero controls) if ``None``.
        options: ``SolverOptions``.

    Returns:
        ``GameSolution``. If grad mode is on and ``theta`` or ``x0`` require grad, its
        ``states``, ``controls`` and ``unknowns`` are differentiable with respect to them by
        the implicit function theorem (see ``implicit.py``).
    """
    opts = options or DEFAULT_OPTIONS
    check_inputs(game, x0, theta)
    needs_grad = torch.is_grad_enabled() and (theta.requires_grad or x0.requires_grad)
    x0d = x0.detach().to(torch.float64)
    thd = theta.detach().to(device=x0.device, dtype=torch.float64)
    if warm_start is not None and not isinstance(warm_start, WarmStart):
        warm_start = warm_start.warm_start()
    if warm_start is not None:
        _check_warm(game, warm_start, x0.shape[0])
    with torch.no_grad():
        U, s, lam, status, iters, res, factors = _solve_all(game, x0d, thd, warm_start, opts, needs_grad)
    if needs_grad:
        U = attach_implicit_gradients(game, theta, x0, U, s, lam, status, factors)
    ro = assembly.rollout(game.structure, x0.to(torch.float64), U)
    struct = game.structure
    return GameSolution(
        states=assembly.joint_states(struct, ro),
        controls=assembly.joint_controls(struct, ro),
        unknowns=U,
        slacks=s.view(-1, struct.T, struct.nc_stage),
        multipliers=lam.view(-1, struct.T, struct.nc_stage),
        converged=status <= Status.CONVERGED_AFTER_RETRY,
        status=status,
        iterations=iters,
        residual=res,
    )


def _check_warm(game, w: WarmStart, B: int) -> None:
    st = game.structure
    if w.U.shape != (B, st.M):
        raise ValueError(f"warm start U must have shape ({B}, {st.M}), got {tuple(w.U.shape)}")
    for name, v in (("slacks", w.slacks), ("multipliers", w.multipliers)):
        if v is not None and v.reshape(B, -1).shape[1] != st.NC:
            raise ValueError(f"warm start {name} must have shape ({B}, {st.T}, {st.nc_stage}), got {tuple(v.shape)}")


def shift_warm_start(game: TrajectoryGame, previous: GameSolution | WarmStart, steps: int = 1) -> WarmStart:
    """Receding-horizon warm start: the previous plan advanced by ``steps`` stages.

    Each body's control sequence, and the slacks and multipliers, move ``steps`` stages
    earlier; the last entries are repeated to fill the horizon.
    """
    w = previous.warm_start() if isinstance(previous, GameSolution) else previous
    st = game.structure
    T = st.T
    idx = torch.arange(T, device=w.U.device).add(steps).clamp(max=T - 1)
    U = w.U.clone()
    order = sorted(range(len(st.m)), key=lambda b: b in {s.source for s in game.shared_controls})
    for b in order:  # sources last, so their values win on shared entries
        ci = st.ctrl_index[b].to(w.U.device)
        seq = w.U[:, ci].view(-1, T, st.m[b])[:, idx]
        U[:, ci] = seq.reshape(U.shape[0], -1)

    def shift(v):
        if v is None:
            return None
        return v.reshape(v.shape[0], T, -1)[:, idx].clone()

    return WarmStart(U, shift(w.slacks), shift(w.multipliers))


def _initial_iterate(game, x0, theta, warm: WarmStart | None, opts: SolverOptions, mu0: float):
    st = game.structure
    B = x0.shape[0]
    if warm is None:
        U = x0.new_zeros(B, st.M)
    else:
        U = warm.U.detach().to(x0).clone()
    ro = assembly.rollout(st, x0, U)
    c, _ = assembly.constraint_values(st, assembly.stage_vector(st, ro), theta)
    c = c.reshape(B, -1)
    if warm is not None and warm.slacks is not None and warm.multipliers is not None:
        s = torch.maximum(c, warm.slacks.detach().to(x0).reshape(B, -1).clamp(min=opts.multiplier_floor))
        s = s.clamp(min=mu0)
        lam = warm.multipliers.detach().to(x0).reshape(B, -1).clamp(min=opts.multiplier_floor)
    else:
        s = c.clamp(min=opts.slack_floor)
        lam = mu0 / s
    return U, s, lam


def _solve_all(game, x0, theta, warm, opts: SolverOptions, keep_factors: bool):
    st = game.structure
    B = x0.shape[0]
    mu0 = opts.mu_init_warm if warm is not None else opts.mu_init
    U, s, lam = _initial_iterate(game, x0, theta, warm, opts, mu0)
    factors = _Factors(B, st.M, x0) if keep_factors else None
    status = torch.full((B,), int(Status.MAX_ITERATIONS), dtype=torch.long, device=x0.device)
    iters = torch.zeros(B, dtype=torch.long, device=x0.device)
    res = torch.full((B,), float("inf"), dtype=x0.dtype, device=x0.device)
    all_idx = torch.arange(B, device=x0.device)
    _iterate(game, x0, theta, U, s, lam, mu0, all_idx, opts, status, iters, res, factors, Status.CONVERGED)
    if opts.retry:
        failed = (status >= Status.MAX_ITERATIONS).nonzero().flatten()
        if failed.numel():
            ropts = opts.replace(barrier=opts.retry_barrier, mu_init=opts.retry_mu_init, max_iter=opts.retry_max_iter)
            Uc, sc, lc = _initial_iterate(game, x0[failed], theta[failed], None, ropts, ropts.mu_init)
            U[failed], s[failed], lam[failed] = Uc, sc, lc
            status[failed] = int(Status.MAX_ITERATIONS)
            iters_before = iters.clone()
            iters[failed] = 0
            _iterate(game, x0, theta, U, s, lam, ropts.mu_init, failed, ropts, status, iters, res, factors,
                     Status.CONVERGED_AFTER_RETRY)
            iters[failed] += iters_before[failed]
    return U, s, lam, status, iters, res, factors


class _Factors:
    """LU factors of the Newton matrix at each instance's solution, for the implicit backward."""

    def __init__(self, B, M, like):
        self.LU = like.new_zeros(B, M, M)
        self.pivots = torch.zeros(B, M, dtype=torch.int32, device=like.device)
        self.D = None  # filled lazily: lam / s at the solution, (B, NC)

    def store(self, idx, K):
        LU, piv, info = torch.linalg.lu_factor_ex(K)
        self.LU[idx], self.pivots[idx] = LU, piv
        return info


def _iterate(game, x0, theta, U, s, lam, mu0, idx, opts: SolverOptions, status, iters, res, factors, success: Status):
    """Newton iterations on the instances ``idx``; the state tensors are updated in place."""
    st = game.structure
    T, nc = st.T, st.nc_stage
    B = x0.shape[0]
    mu = torch.full((B,), mu0, dtype=x0.dtype, device=x0.device)
    for _ in range(opts.max_iter + 1):
        if idx.numel() == 0:
            break
        sel = (lambda v: v) if idx.numel() == B else (lambda v: v[idx])
        Ua, sa, la = sel(U), sel(s), sel(lam)
        b = Ua.shape[0]
        lin = assembly.evaluate(st, sel(x0), sel(theta), Ua, la.view(b, T, nc), sa.view(b, T, nc))
        rp = lin.c.reshape(b, -1) - sa
        r = _residual(lin.G, rp, sa, la)
        res[idx] = r
        bad = ~torch.isfinite(r)
        done = (r <= opts.tol) & ~bad
        status[idx[bad]] = int(Status.NUMERICAL_FAILURE)
        status[idx[done]] = int(success)
        step = ~(done | bad) & (sel(iters) < opts.max_iter)
        want_k = (step | done) if factors is not None else step
        if not want_k.any():
            break
        every = bool(want_k.all())
        sub = lin if every else lin.subset(want_k)
        K = assembly.newton_matrix(st, sub)
        if factors is not None and done.any():
            factors.store(idx[done], K[done[want_k]])
        if not step.any():
            break
        on = step[want_k]
        if not bool(on.all()):
            K, sub = K[on], sub.subset(on)
        gi = idx[step]
        dU, ds, dl, mu_new, ok = _direction(st, sub, K, sa[step], la[step], rp[step], sel(mu)[step], opts)
        alpha = _fraction_to_boundary(sa[step], ds, la[step], dl, opts.tau)[:, None]
        U[gi], s[gi], lam[gi] = Ua[step] + alpha * dU, sa[step] + alpha * ds, la[step] + alpha * dl
        mu[gi] = mu_new
        iters[gi] += 1
        status[gi[~ok]] = int(Status.NUMERICAL_FAILURE)
        idx = gi[ok]


def _direction(st, sub, K, s, lam, rp, mu, opts: SolverOptions):
    """Newton direction from the linearization ``sub`` and its Newton matrix ``K``."""
    LU, piv, info = torch.linalg.lu_factor_ex(K)
    sing = info != 0
    if sing.any():
        eye = torch.eye(st.M, dtype=K.dtype, device=K.device)
        scale = K[sing].abs().amax((-1, -2), keepdim=True).clamp(min=1.0)
        LU2, piv2, info2 = torch.linalg.lu_factor_ex(K[sing] + opts.regularization * scale * eye)
        LU[sing], piv[sing] = LU2, piv2
        info = info.clone()
        info[sing] = info2
    dU, ds, dl, mu_new = _newton_step(st, sub, sub.G, LU, piv, s, lam, rp, mu, opts)
    ok = (info == 0) & torch.isfinite(dU).all(-1) & torch.isfinite(ds).all(-1) & torch.isfinite(dl).all(-1)
    zero = lambda v: torch.where(ok[:, None], v, torch.zeros_like(v))  # noqa: E731
    return zero(dU), zero(ds), zero(dl), torch.where(ok, mu_new, mu), ok


def _residual(G, rp, s, lam):
    parts = [G.abs().amax(-1)]
    if rp.shape[-1]:
        parts += [rp.abs().amax(-1), (s * lam).amax(-1)]
    return torch.stack(parts, -1).amax(-1)


def _fraction_to_boundary(s, ds, lam, dl, tau):
    """Largest step in (0, 1] keeping ``s + a ds >= (1 - tau) s`` and the same for ``lam``."""
    ratio = torch.cat((-ds / s, -dl / lam), -1)
    worst = ratio.amax(-1).clamp(min=0.0)
    return torch.where(worst > 0, torch.clamp(tau / worst, max=1.0), torch.ones_like(worst))


def _solve_direction(st, sub, G, LU, piv, s, lam, rp, target_mu, corr):
    b = s.shape[0]
    T, nc = st.T, st.nc_stage
    rho = (target_mu[:, None] - s * lam - lam * rp - corr) / s
    At_rho = assembly.project(st, sub, assembly.constraint_transpose(st, sub, rho.view(b, T, nc)))
    rhs = -G + At_rho
    dU = torch.linalg.lu_solve(LU, piv, rhs[..., None]).squeeze(-1)
    AdU = assembly.constraint_jvp(st, sub, dU).reshape(b, -1)
    ds = rp + AdU
    dl = rho - (lam / s) * AdU
    return dU, ds, dl


def _newton_step(st, sub, G, LU, piv, s, lam, rp, mu, opts: SolverOptions):
    if opts.barrier == "mehrotra" and s.shape[-1]:
        zero = torch.zeros_like(mu)
        dU, ds, dl = _solve_direction(st, sub, G, LU, piv, s, lam, rp, zero, 0.0)
        a = _fraction_to_boundary(s, ds, lam, dl, 1.0)[:, None]
        mu_cur = (s * lam).mean(-1)
        mu_aff = ((s + a * ds) * (lam + a * dl)).mean(-1)
        sigma = (mu_aff / mu_cur).clamp(0.0, 1.0) ** 3
        target = sigma * mu_cur
        dU, ds, dl = _solve_direction(st, sub, G, LU, piv, s, lam, rp, target, ds * dl)
        return dU, ds, dl, target
    # monotone barrier: shrink mu once the barrier problem is solved to 10 mu
    dU, ds, dl = _solve_direction(st, sub, G, LU, piv, s, lam, rp, mu, 0.0)
    r_mu = G.abs().amax(-1)
    if s.shape[-1]:
        r_mu = torch.maximum(r_mu, torch.maximum(rp.abs().amax(-1), (s * lam - mu[:, None]).abs().amax(-1)))
    mu_next = torch.where(r_mu <= 10 * mu, torch.clamp(opts.mu_decrease * mu, min=opts.tol / 10), mu)
    return dU, ds, dl, mu_next
