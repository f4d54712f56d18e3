"""Implicit gradients of the equilibrium with respect to ``theta`` and ``x0``.

At a solution ``(U*, s*, lam*)`` of the barrier-perturbed KKT system (barrier ``mu`` at its
final, tiny value) the perturbation equations are

    H dU - A^T dlam = -G_theta dtheta,    A dU - ds = -c_theta dtheta,    lam ds + s dlam = 0.

The constraint rows are split by how strongly active they are. Rows with ``lam / s <= 1e6``
(inactive, weakly or moderately active) are condensed as in the forward Newton step,
``dlam = -D (A dU + c_theta)`` with ``D = lam / s``; rows with ``lam / s > 1e6`` (strongly
active: the solver's final barrier made their slack tiny) keep their multiplier, with
``ds = -E dlam``, ``E = s / lam < 1e-6``. This gives the well-conditioned system

    [ K_D   -A_E^T ] [ dU     ]      [ Phi_theta   ]     K_D = H + A_D^T D A_D,
    [ A_E    E     ] [ dlam_E ] = -  [ c_E,theta   ],    Phi = G + A_D^T D c_D  (A held fixed)

which is algebraically the same as the condensed one but avoids the ``lam / s ~ 1e12`` entries
that tight tolerances put at active constraints (with them, the condensed solve loses about
4 digits here); entries up to ``1e6`` cost at most about 10 digits of 16, and keeping them
condensed keeps the system about the size of the forward one. The
vector-Jacobian product of an upstream ``g = dL/dU*`` solves ``J^T w = (g, 0)`` once and sets
``dL/d(theta, x0) = -(w_U . dPhi + w_E . dc_E)``, one autograd call through ``Phi`` and ``c``.
The backward costs about one Newton iteration: one evaluation at the solution (its Hessians
assemble ``K_D``, its recorded gradient and constraints give the vector-Jacobian product), one
Newton matrix and one factorization (the forward's factorization of the condensed matrix is not
reused, because of that conditioning). The bordered systems are factorized in buckets of
instances with similar numbers of strongly active rows (``BUCKET_ROWS``), each padded only to
its bucket's largest count.

Behaviour at constraints: strongly active ones keep the solution on them, inactive ones are
ignored, weakly active ones (``lam ~ s ~ sqrt(mu)``) get a smooth blend: these are the exact
derivatives of the barrier-smoothed solution, within O(sqrt(mu)) of a one-sided derivative of
the unsmoothed one. ``tests/solver/test_gradients.py`` checks them with ``gradcheck``.

Instances that did not converge get zero gradient; callers see them in
``GameSolution.status`` and should mask them out of losses.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from . import assembly
from .newton import newton_matrix
from .result import Status

Tensor = torch.Tensor

#: rows with ``lam / s`` above this are kept uncondensed in the backward system
CONDENSE_BELOW = 1e6
#: instances whose strongly active counts round up to the same multiple of this share one
#: bordered system, padded to the largest count among them (not the whole batch's); 0: one
#: system for the whole batch, padded to its largest count (the backward before buckets)
BUCKET_ROWS = 8


def _bordered_adjoint_solve(K: Tensor, AE: Tensor, E: Tensor, g: Tensor, counts: Tensor) -> tuple[Tensor, Tensor]:
    """``w`` solving ``J^T w = (g, 0)`` with ``J = [[K, -AE^T], [AE, diag(E)]]`` per instance.

    ``AE: (B, nE, M)`` and ``E: (B, nE)`` hold each instance's ``counts[b]`` strongly active
    rows first (rows past that are zero in ``AE``). Returns ``w: (B, M + nE)`` (zero past each
    bucket's size) and whether each instance's factorization succeeded (``_bordered_solve``).
    """
    rhs = torch.cat((g, g.new_zeros(g.shape[0], AE.shape[1])), 1)[..., None]
    w, solved = _bordered_solve(K, AE, E, rhs, counts, adjoint=True)
    return w[..., 0], solved


def _bordered_solve(K: Tensor, AE: Tensor, E: Tensor, rhs: Tensor, counts: Tensor,
                    adjoint: bool) -> tuple[Tensor, Tensor]:
    """``J y = rhs`` (or ``J^T y = rhs`` with ``adjoint``), ``J = [[K, -AE^T], [AE, diag(E)]]``,
    for ``rhs: (B, M + nE, k)`` (``k`` right-hand sides, one factorization).

    Instances are solved in buckets of similar count, each bordered system padded with
    decoupled unit rows only to its bucket's largest count, so one instance with many active
    constraints does not size everyone's system (the LU costs ``(M + n)^3``). Right-hand-side
    rows past an instance's count are ignored; ``y`` is zero there.
    """
    B, M = K.shape[0], K.shape[-1]
    nE, k = AE.shape[1], rhs.shape[-1]
    y = rhs.new_zeros(B, M + nE, k)
    solved = torch.zeros(B, dtype=torch.bool, device=K.device)
    keys = (counts + BUCKET_ROWS - 1) // BUCKET_ROWS if BUCKET_ROWS > 0 else torch.zeros_like(counts)
    for key in torch.unique(keys).tolist():
        idx = (keys == key).nonzero().squeeze(1)
        n = int(counts[idx].max())
        Kb = K[idx]
        if n:
            AEb, Eb = AE[idx, :n], E[idx, :n]
            J = torch.cat((torch.cat((Kb, -AEb.transpose(1, 2)), 2), torch.cat((AEb, torch.diag_embed(Eb)), 2)), 1)
            # the rows of the bucket's padding (past an instance's own count) are decoupled units
            own = torch.arange(n, device=K.device)[None] < counts[idx][:, None]
            rb = torch.cat((rhs[idx, :M], rhs[idx, M:M + n] * own[..., None]), 1)
        else:
            J, rb = Kb, rhs[idx, :M]
        # a system with a non-finite entry (an instance whose solve diverged) is replaced by the
        # identity before the factorization: LAPACK may return invalid pivots for it, which
        # would make lu_solve raise for the whole batch; it is reported as not solved
        finite = torch.isfinite(J).flatten(1).all(-1) & torch.isfinite(rb).flatten(1).all(-1)
        if not finite.all():
            eye = torch.eye(J.shape[-1], dtype=J.dtype, device=J.device).expand_as(J)
            J = torch.where(finite[:, None, None], J, eye)
            rb = torch.where(finite[:, None, None], rb, torch.zeros_like(rb))
        LU, piv, info = torch.linalg.lu_factor_ex(J)
        y[idx, :M + n] = torch.linalg.lu_solve(LU, piv, rb, adjoint=adjoint)
        solved[idx] = (info == 0) & finite
    return y, solved


def _system(game, theta: Tensor, x0: Tensor, U: Tensor, s: Tensor, lam: Tensor, need_theta: bool, need_x0: bool):
    """The bordered system at a solution and the recorded map ``F(theta, x0) = (Phi, c_E)``.

    Returns ``(th, x, K, AE, E, counts, F)``: the leaves ``th``, ``x`` (requiring grad as
    asked), the system's blocks, and ``F: (B, M + nE)``, recorded with respect to ``th`` and
    ``x`` (sensitivities, constraint Jacobians and ``D`` held fixed), whose derivative is the
    right-hand side of the perturbation equations.
    """
    st = game.structure
    B, M, T, nc = U.shape[0], st.M, st.T, st.nc_stage
    active = lam > CONDENSE_BELOW * s  # (B, NC): strongly active rows keep their multiplier
    D = torch.where(active, torch.zeros_like(s), lam / s)
    # one evaluation serves both: its Hessians (no graph needed) build the system, and its
    # gradient and constraints (recorded) are differentiated for the right-hand sides
    with torch.enable_grad():
        th = theta.detach().to(U.dtype).requires_grad_(need_theta)
        x = x0.detach().to(U.dtype).requires_grad_(need_x0)
        lin = assembly.evaluate(st, x, th, U, lam.view(B, T, nc), s.view(B, T, nc), D=D.view(B, T, nc))
    with torch.no_grad():
        lin0 = lin.detached()
        K = newton_matrix(st, lin0)
        counts = active.sum(-1)  # (B,), zeros without constraints
        nE = int(counts.max()) if B else 0
        if nE:
            # the active rows of each instance first; rows past an instance's count are masked
            order = torch.argsort((~active).to(torch.int8), dim=-1, stable=True)[:, :nE]
            valid = active.gather(1, order)
            AE = assembly.constraint_jacobian(st, lin0, rows=order) * valid[..., None]
            E = torch.where(valid, (s / lam).gather(1, order), torch.ones_like(valid, dtype=U.dtype))
        else:  # no strongly active row anywhere: the condensed system alone
            AE, E = K.new_zeros(B, 0, M), K.new_zeros(B, 0)
    with torch.enable_grad():
        F = lin.G
        if nc:
            c = lin.c.reshape(B, st.NC)
            # sensitivities and constraint Jacobians held constant: the detached view built above
            F = F + assembly.project(st, lin0, assembly.constraint_transpose(st, lin0, (D * c).view(B, T, nc)))
            if nE:
                F = torch.cat((F, c.gather(1, order) * valid), 1)
    return th, x, K, AE, E, counts, F


class _ImplicitSolution(torch.autograd.Function):
    @staticmethod
    def forward(ctx, theta, x0, U, payload):
        ctx.payload = payload
        return U.clone()

    @staticmethod
    def backward(ctx, gU):
        game, theta, x0, U, s, lam, ok = ctx.payload
        need_theta, need_x0 = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        M = game.structure.M
        g = torch.where(ok[:, None], gU.to(U.dtype), torch.zeros_like(gU, dtype=U.dtype))
        th, x, K, AE, E, counts, F = _system(game, theta, x0, U, s, lam, need_theta, need_x0)
        with torch.no_grad():
            w, solved = _bordered_adjoint_solve(K, AE, E, g, counts)
            good = ok & solved & torch.isfinite(w).all(-1)
            w = torch.where(good[:, None], w, torch.zeros_like(w))
        with torch.enable_grad():
            obj = (w[:, :M] * F[:, :M]).sum() + (w[:, M:F.shape[1]] * F[:, M:]).sum()
            wrt = [t for t, need in ((th, need_theta), (x, need_x0)) if need]
            grads = torch.autograd.grad(obj, wrt, allow_unused=True)
        grads = [torch.zeros_like(t) if gr is None else -gr for t, gr in zip(wrt, grads)]
        out_theta = grads.pop(0).to(theta.dtype) if need_theta else None
        out_x0 = grads.pop(0).to(x0.dtype) if need_x0 else None
        return out_theta, out_x0, None, None


def attach_implicit_gradients(game, theta: Tensor, x0: Tensor, U: Tensor, s: Tensor, lam: Tensor, status: Tensor,
                              unconverged: bool = False) -> Tensor:
    """``U`` as a differentiable function of ``theta`` and ``x0`` (identity in the forward).

    ``s, lam: (B, NC)`` are the solution's slacks and multipliers. Converged instances get the
    implicit derivatives; with ``unconverged`` also those stopped at the iteration limit.
    """
    ok = status <= (Status.MAX_ITERATIONS if unconverged else Status.CONVERGED_AFTER_RETRY)
    payload = (game, theta.detach().to(x0.device), x0.detach(), U, s, lam, ok)
    return _ImplicitSolution.apply(theta, x0, U, payload)


@dataclass
class Tangents:
    """Forward-mode derivatives of an equilibrium along ``k`` directions (``solution_tangents``).

    Attributes:
        unknowns: ``(B, M, k)`` derivatives of the free controls ``U*``.
        states: ``(B, T+1, n_total, k)`` derivatives of the joint states ``x_0 .. x_T``.
        controls: ``(B, T, m_total, k)`` derivatives of the joint controls.
        valid: ``(B,)`` bool: the instance converged and its system was solved; the others
            have zero derivatives (as the reverse mode gives them zero gradient).
    """

    unknowns: Tensor
    states: Tensor
    controls: Tensor
    valid: Tensor


def solution_tangents(game, x0: Tensor, theta: Tensor, solution, dtheta: Tensor | None = None,
                      dx0: Tensor | None = None, unconverged: bool = False) -> Tangents:
    """Forward-mode implicit derivatives of ``solution`` (of ``solve(game, x0, theta)``) along
    ``k`` directions at once: ``dtheta: (B, p, k)`` and/or ``dx0: (B, n_total, k)`` (a missing
    one is zero; ``(B, p)`` / ``(B, n_total)`` is one direction).

    The same bordered system as the reverse mode (see the module docstring), factorized once
    per instance, with one right-hand side per direction: ``k`` columns of the Jacobian for
    about the cost of one backward pass, where building them from vector-Jacobian products
    would take one backward pass per output entry. ``solution_jacobian`` is the common case of
    unit directions of ``theta``. With ``unconverged``, instances stopped at the iteration limit
    get derivatives of their last iterate too (``SolverOptions.differentiate_unconverged``).
    """
    st = game.structure
    B = x0.shape[0]
    dev, dt = x0.device, torch.float64
    if dtheta is None and dx0 is None:
        raise ValueError("solution_tangents needs dtheta or dx0 (a direction of theta or x0)")
    dth = _directions(dtheta, (B, theta.shape[-1]), "dtheta", dev)
    dxx = _directions(dx0, (B, x0.shape[-1]), "dx0", dev)
    ks = {d.shape[-1] for d in (dth, dxx) if d is not None}
    if len(ks) != 1:
        raise ValueError(f"dtheta and dx0 must have the same number of directions, got {sorted(ks)}")
    k = ks.pop()
    U = solution.unknowns.detach().to(dt)
    s = solution.slacks.detach().to(dt).reshape(B, st.NC)
    lam = solution.multipliers.detach().to(dt).reshape(B, st.NC)
    status = solution.status.to(dev)
    ok = status <= (Status.MAX_ITERATIONS if unconverged else Status.CONVERGED_AFTER_RETRY)
    x0d, thd = x0.detach().to(dt), theta.detach().to(device=dev, dtype=dt)
    th, x, K, AE, E, counts, F = _system(game, thd, x0d, U, s, lam, True, True)
    R = _linear_jvp(F, (th, x), (dth, dxx), k)  # (B, M + nE, k): dF along each direction
    with torch.no_grad():
        y, solved = _bordered_solve(K, AE, E, R, counts, adjoint=False)
        valid = ok & solved & torch.isfinite(y).flatten(1).all(-1)
        dU = torch.where(valid[:, None, None], -y[:, :st.M], torch.zeros_like(y[:, :st.M]))
    # the rollout is differentiated along (dU, dx0): states and controls of each direction
    with torch.enable_grad():
        Ul = U.clone().requires_grad_(True)
        xl = x0d.clone().requires_grad_(True)
        ro = assembly.rollout(st, xl, Ul)
        out = torch.cat((assembly.joint_states(st, ro).flatten(1), assembly.joint_controls(st, ro).flatten(1)), 1)
    D = _linear_jvp(out, (Ul, xl), (dU, dxx), k)
    n_states = (st.T + 1) * x0.shape[-1]
    states = D[:, :n_states].reshape(B, st.T + 1, x0.shape[-1], k)
    controls = D[:, n_states:].reshape(B, st.T, -1, k)
    return Tangents(dU, states, controls, valid)


def solution_jacobian(game, x0: Tensor, theta: Tensor, solution, columns=None, unconverged: bool = False) -> Tangents:
    """The Jacobian of ``solution`` with respect to the entries ``columns`` of ``theta`` (all
    by default): ``solution_tangents`` along their unit directions, so ``.states[..., j]`` is
    ``d states / d theta[:, columns[j]]``."""
    B, p = theta.shape
    cols = list(range(p)) if columns is None else [int(c) for c in columns]
    if not cols or any(not 0 <= c < p for c in cols):
        raise ValueError(f"columns must be indices of theta's {p} entries, got {columns!r}")
    d = torch.zeros(B, p, len(cols), dtype=torch.float64, device=x0.device)
    for j, c in enumerate(cols):
        d[:, c, j] = 1.0
    return solution_tangents(game, x0, theta, solution, dtheta=d, unconverged=unconverged)


def _directions(d, shape, name: str, device):
    if d is None:
        return None
    d = torch.as_tensor(d, dtype=torch.float64, device=device)
    if tuple(d.shape) == shape:
        d = d[..., None]
    if d.ndim != 3 or tuple(d.shape[:2]) != shape:
        raise ValueError(f"{name} must have shape {shape} or {shape + ('k',)}, got {tuple(d.shape)}")
    return d


def _linear_jvp(out: Tensor, inputs, directions, k: int) -> Tensor:
    """``d out`` along ``k`` directions of ``inputs`` (``None``: zero) by the double-backward
    trick: the vector-Jacobian product ``J^T u`` is linear in ``u``, so its derivative with
    respect to ``u`` along ``v`` is ``J v``. ``out: (B, N)`` recorded; returns ``(B, N, k)``."""
    B, N = out.shape
    res = out.new_zeros(B, N, k)
    pairs = [(i, d) for i, d in zip(inputs, directions) if d is not None and i.requires_grad]
    if not pairs or not out.requires_grad:
        return res
    with torch.enable_grad():
        u = torch.zeros_like(out, requires_grad=True)
        vjps = torch.autograd.grad((u * out).sum(), [i for i, _ in pairs], create_graph=True, allow_unused=True)
        terms = [(g, d) for g, (_, d) in zip(vjps, pairs) if g is not None and g.requires_grad]
        for j in range(k):
            if not terms:
                break
            lin = sum((g * d[..., j]).sum() for g, d in terms)
            (res[..., j],) = torch.autograd.grad(lin, u, retain_graph=j < k - 1, allow_unused=False)
    return res
