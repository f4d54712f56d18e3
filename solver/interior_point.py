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
retried from cold starts with the settings of ``SolverOptions.retries`` (a damped
predictor-corrector from a more centred start, then the monotone barrier rule). The outcome is in
``GameSolution.status``; nothing is raised for a failed instance.

All computation is float64 on the device of ``x0``.
"""
from __future__ import annotations

import torch

from . import assembly, compiled
from .game import TrajectoryGame
from .implicit import attach_implicit_gradients
from .parameters import check_theta
from .result import GameSolution, SolverOptions, Status, WarmStart

Tensor = torch.Tensor

DEFAULT_OPTIONS = SolverOptions()


def player_costs(game: TrajectoryGame, x0: Tensor, theta: Tensor, U: Tensor, per_stage: bool = False) -> Tensor:
    """Costs ``(B, N)`` of every player for free controls ``U: (B, M)`` (e.g. ``solution.unknowns``)."""
    check_inputs(game, x0, theta)
    return assembly.player_costs(game.structure, x0.to(torch.float64), theta.to(x0.device, torch.float64),
                                 U.to(torch.float64), per_stage)


def stage_costs(game: TrajectoryGame, x_next: Tensor, u: Tensor, theta: Tensor) -> Tensor:
    """Every player's stage cost ``(B, N)`` of applying joint controls ``u: (B, m)`` and
    reaching joint states ``x_next: (B, n)`` (what a simulator's reward is made of)."""
    st = game.structure
    if x_next.shape[-1] != st.state_dim or u.shape[-1] != st.control_dim:
        raise ValueError(f"expected states (B, {st.state_dim}) and controls (B, {st.control_dim}), "
                         f"got {tuple(x_next.shape)} and {tuple(u.shape)}")
    ro = assembly.Rollout(
        [torch.stack((x_next.new_zeros(x_next.shape[0], st.n[b]), x_next[:, st.xoff[b] : st.xoff[b + 1]]), 1)
         for b in range(len(st.n))],
        [u[:, None, st.uoff[b] : st.uoff[b + 1]] for b in range(len(st.n))],
    )
    z = assembly.stage_vector(st, ro)
    return assembly.stage_player_costs(st, z, theta.to(z.dtype))[:, 0]


def constraint_values(game: TrajectoryGame, x0: Tensor, theta: Tensor, U: Tensor) -> Tensor:
    """Constraint values ``(B, T, nc)`` (feasible where ``>= 0``) for free controls ``U``."""
    check_inputs(game, x0, theta)
    st = game.structure
    ro = assembly.rollout(st, x0.to(torch.float64), U.to(torch.float64))
    return assembly.constraint_values(st, assembly.stage_vector(st, ro), theta.to(x0.device, torch.float64))[0]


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
        U, s, lam, status, iters, res = _solve_all(game, x0d, thd, warm_start, opts)
    if needs_grad:
        U = attach_implicit_gradients(game, theta, x0, U, s, lam, status, opts.differentiate_unconverged)
    ro = assembly.rollout(game.structure, x0.to(torch.float64), U)
    struct = game.structure
    return GameSolution(
        states=assembly.joint_states(struct, ro),
        controls=assembly.joint_controls(struct, ro),
        unknowns=U,
        slacks=s.view(x0.shape[0], struct.T, struct.nc_stage),
        multipliers=lam.view(x0.shape[0], struct.T, struct.nc_stage),
        converged=status <= Status.CONVERGED_AFTER_RETRY,
        status=status,
        iterations=iters,
        residual=res,
    )


def _check_warm(game, w: WarmStart, B: int) -> None:
    st = game.structure
    if w.U.shape != (B, st.M):
        raise ValueError(f"warm start U must have shape ({B}, {st.M}), got {tuple(w.U.shape)}")
    if w.valid is not None and tuple(w.valid.shape) != (B,):
        raise ValueError(f"warm start valid mask must have shape ({B},), got {tuple(w.valid.shape)}")
    for name, v in (("slacks", w.slacks), ("multipliers", w.multipliers)):
        if v is not None and v.numel() != B * st.NC:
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
        return v.reshape(v.shape[0], T, st.nc_stage)[:, idx].clone()

    return WarmStart(U, shift(w.slacks), shift(w.multipliers), w.valid)


def _initial_iterate(game, x0, theta, warm: WarmStart | None, opts: SolverOptions, mu_cold: float):
    """Initial ``(U, s, lam, mu)``. Cold rows: zero controls, ``s = max(c, slack_floor)``,
    ``lam = mu / s``; warm rows (all of ``warm``, or those its ``valid`` mask selects): the
    warm start's controls, slacks and multipliers clamped away from zero, small ``mu``."""
    st = game.structure
    B = x0.shape[0]
    rows = torch.zeros(B, dtype=torch.bool, device=x0.device)
    U = x0.new_zeros(B, st.M)
    if warm is not None:
        rows = torch.ones_like(rows) if warm.valid is None else warm.valid.to(x0.device).bool()
        U[rows] = warm.U.detach().to(x0)[rows]
    ro = assembly.rollout(st, x0, U)
    c, _ = assembly.constraint_values(st, assembly.stage_vector(st, ro), theta)
    c = c.reshape(B, st.NC)
    s = c.clamp(min=opts.slack_floor)
    lam = mu_cold / s
    mu = torch.full((B,), mu_cold, dtype=x0.dtype, device=x0.device)
    if warm is not None and warm.slacks is not None and warm.multipliers is not None and rows.any():
        mu0 = opts.mu_init_warm
        ws = warm.slacks.detach().to(x0).reshape(B, st.NC)[rows].clamp(min=opts.multiplier_floor)
        s[rows] = torch.maximum(c[rows], ws).clamp(min=mu0)
        lam[rows] = warm.multipliers.detach().to(x0).reshape(B, st.NC)[rows].clamp(min=opts.multiplier_floor)
        mu[rows] = mu0
    elif warm is not None and rows.any():
        mu[rows] = opts.mu_init_warm
    return U, s, lam, mu


def _solve_all(game, x0, theta, warm, opts: SolverOptions):
    """Run the batch to completion. State per instance: iterate ``(U, s, lam)``, barrier ``mu``,
    attempt (0: first, k: the k-th cold retry of ``opts.retries``), iterations of the attempt,
    a count of consecutive stalled steps and the damping. An instance whose attempt stalls
    (``stall_steps`` steps shorter than ``stall_alpha``), fails numerically or reaches its
    iteration limit is restarted cold with the next attempt's settings *inside the same loop*,
    so retries share the batched iterations of the others."""
    st = game.structure
    T, nc = st.T, st.nc_stage
    B, dev = x0.shape[0], x0.device
    retries = opts.retries if opts.retry else ()
    # per attempt: iteration limit, monotone barrier rule, damping
    limits = torch.tensor([opts.max_iter] + [a.max_iter for a in retries], device=dev)
    monotone = torch.tensor([opts.barrier == "monotone"] + [a.barrier == "monotone" for a in retries], device=dev)
    damped = torch.tensor([opts.damping] + [a.damping for a in retries], device=dev)
    taus = torch.tensor([opts.tau] + [opts.tau if a.tau is None else a.tau for a in retries], dtype=x0.dtype, device=dev)
    use_compiled = compiled.enabled(opts)
    evaluate, newton = (compiled.pass_kernels if use_compiled else compiled.eager_kernels)(st)
    newton_step = compiled.kernel(st, "newton_step", _newton_step) if use_compiled else _newton_step
    U, s, lam, mu = _initial_iterate(game, x0, theta, warm, opts, opts.mu_init)
    status = torch.full((B,), int(Status.MAX_ITERATIONS), dtype=torch.long, device=dev)
    iters = torch.zeros(B, dtype=torch.long, device=dev)  # over all attempts
    attempt_iters = torch.zeros(B, dtype=torch.long, device=dev)
    attempt = torch.zeros(B, dtype=torch.long, device=dev)
    stalled = torch.zeros(B, dtype=torch.long, device=dev)
    damp = torch.zeros(B, dtype=x0.dtype, device=dev)  # Levenberg-Marquardt damping per instance
    res = torch.full((B,), float("inf"), dtype=x0.dtype, device=dev)
    idx = torch.arange(B, device=dev)
    for _ in range(int(limits.sum()) + len(retries) + 2):
        if idx.numel() == 0:
            break
        # ``idx`` is kept sorted, so the full batch is exactly ``arange(B)``
        sel = (lambda v: v) if idx.numel() == B else (lambda v: v[idx])
        Ua, sa, la = sel(U), sel(s), sel(lam)
        b = Ua.shape[0]
        lin = evaluate(sel(x0), sel(theta), Ua, la.view(b, T, nc), sa.view(b, T, nc))
        rp = lin.c.reshape(b, st.NC) - sa
        r = _residual(lin.G, rp, sa, la)
        res[idx] = r
        bad = ~torch.isfinite(r)
        done = (r <= opts.tol) & ~bad
        att = sel(attempt)
        status[idx[done]] = torch.where(att[done] == 0, int(Status.CONVERGED), int(Status.CONVERGED_AFTER_RETRY))
        give_up = ~(done | bad) & ((sel(attempt_iters) >= limits[att]) | (sel(stalled) >= opts.stall_steps))
        restart = (give_up | bad) & (att < len(retries))
        status[idx[bad & ~restart]] = int(Status.NUMERICAL_FAILURE)
        if restart.any():
            ri = idx[restart]
            nxt = attempt[ri] + 1
            for k in nxt.unique().tolist():  # at most len(retries) groups
                rk = ri[nxt == k]
                U[rk], s[rk], lam[rk], mu[rk] = _initial_iterate(game, x0[rk], theta[rk], None, opts, retries[k - 1].mu_init)
            attempt[ri], attempt_iters[ri], stalled[ri], damp[ri] = nxt, 0, 0, 0.0
            status[ri] = int(Status.MAX_ITERATIONS)
        step = ~(done | bad | give_up)
        idx_next = idx[restart]
        if step.any():
            sub = lin if bool(step.all()) else lin.subset(step)
            K = newton(sub)
            gi = idx[step]
            dU, ds, dl, mu_new, ok = _direction(st, sub, K, sa[step], la[step], rp[step], sel(mu)[step], opts,
                                                monotone[attempt[gi]], damp[gi], newton_step)
            alpha = _fraction_to_boundary(sa[step], ds, la[step], dl, taus[attempt[gi]])[:, None]
            damp[gi] = torch.where(damped[attempt[gi]], _next_damping(damp[gi], alpha[:, 0], opts), damp[gi])
            U[gi], s[gi], lam[gi] = Ua[step] + alpha * dU, sa[step] + alpha * ds, la[step] + alpha * dl
            mu[gi] = mu_new
            iters[gi] += 1
            attempt_iters[gi] += 1
            stalled[gi] = torch.where(alpha[:, 0] < opts.stall_alpha, stalled[gi] + 1, 0)
            status[gi[~ok]] = int(Status.NUMERICAL_FAILURE)
            idx_next = torch.cat((gi[ok], idx_next))
        # sorted: row i of every per-instance tensor must stay instance i (``sel`` relies on it)
        idx = idx_next.sort().values
    return U, s, lam, status, iters, res


def _next_damping(damp: Tensor, alpha: Tensor, opts: SolverOptions) -> Tensor:
    """Short steps (the boundary blocks a direction that wants to go far) raise the damping
    tenfold, full steps lower it tenfold, down to 0 (plain Newton)."""
    up = torch.clamp(damp * 10, min=opts.damping_min, max=opts.damping_max)
    down = torch.where(damp / 10 < opts.damping_min, torch.zeros_like(damp), damp / 10)
    return torch.where(alpha < opts.damping_below, up, torch.where(alpha > opts.damping_above, down, damp))


def _direction(st, sub, K, s, lam, rp, mu, opts: SolverOptions, monotone: Tensor, damp: Tensor | None = None,
               newton_step=None):
    """Newton direction from the linearization ``sub`` and its Newton matrix ``K``; instances
    flagged ``monotone`` use the monotone barrier rule, the others the predictor-corrector. ``damp (b,)`` adds ``damp * mean|diag K|``
    to the diagonal (a Levenberg-Marquardt step in the stationarity rows). ``newton_step``:
    ``_newton_step`` or its compiled kernel (``compiled.kernel``)."""
    newton_step = newton_step or _newton_step
    if damp is not None and bool((damp > 0).any()):
        diag = torch.diagonal(K, dim1=-2, dim2=-1)
        K = K.clone()
        torch.diagonal(K, dim1=-2, dim2=-1).add_((damp * diag.abs().mean(-1))[:, None])
    LU, piv, info = torch.linalg.lu_factor_ex(K)
    sing = info != 0
    if sing.any():
        eye = torch.eye(st.M, dtype=K.dtype, device=K.device)
        scale = K[sing].abs().amax((-1, -2), keepdim=True).clamp(min=1.0)
        LU2, piv2, info2 = torch.linalg.lu_factor_ex(K[sing] + opts.regularization * scale * eye)
        LU[sing], piv[sing] = LU2, piv2
        info = info.clone()
        info[sing] = info2
    if monotone.all() or not monotone.any():
        dU, ds, dl, mu_new = newton_step(st, sub, sub.G, LU, piv, s, lam, rp, mu, opts, bool(monotone.all()))
    else:
        a = newton_step(st, sub, sub.G, LU, piv, s, lam, rp, mu, opts, False)
        b = newton_step(st, sub, sub.G, LU, piv, s, lam, rp, mu, opts, True)
        pick = lambda x, y: torch.where(monotone.view(-1, *([1] * (x.ndim - 1))), y, x)  # noqa: E731
        dU, ds, dl, mu_new = (pick(x, y) for x, y in zip(a, b))
    ok = (info == 0) & torch.isfinite(dU).all(-1) & torch.isfinite(ds).all(-1) & torch.isfinite(dl).all(-1)
    zero = lambda v: torch.where(ok[:, None], v, torch.zeros_like(v))  # noqa: E731
    return zero(dU), zero(ds), zero(dl), torch.where(ok, mu_new, mu), ok


def _residual(G, rp, s, lam):
    parts = [G.abs().amax(-1)]
    if rp.shape[-1]:
        parts += [rp.abs().amax(-1), (s * lam).amax(-1)]
    return torch.stack(parts, -1).amax(-1)


def _fraction_to_boundary(s, ds, lam, dl, tau):
    """Largest step in (0, 1] keeping ``s + a ds >= (1 - tau) s`` and the same for ``lam``
    (``tau``: a number or one per instance)."""
    if not s.shape[-1]:
        return s.new_ones(s.shape[0])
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
    AdU = assembly.constraint_jvp(st, sub, dU).reshape(b, st.NC)
    ds = rp + AdU
    dl = rho - (lam / s) * AdU
    return dU, ds, dl


def _newton_step(st, sub, G, LU, piv, s, lam, rp, mu, opts: SolverOptions, monotone: bool):
    if not monotone and s.shape[-1]:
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
    if not s.shape[-1]:
        return dU, ds, dl, mu
    r_mu = torch.maximum(G.abs().amax(-1), torch.maximum(rp.abs().amax(-1), (s * lam - mu[:, None]).abs().amax(-1)))
    mu_next = torch.where(r_mu <= 10 * mu, torch.clamp(opts.mu_decrease * mu, min=opts.tol / 10), mu)
    return dU, ds, dl, mu_next
