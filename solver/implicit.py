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
    rows first (rows past that are zero in ``AE``). Instances are solved in buckets of similar
    count, each bordered system padded with decoupled unit rows only to its bucket's largest
    count, so one instance with many active constraints does not size everyone's system (the
    LU costs ``(M + n)^3``). Returns ``w: (B, M + nE)`` (zero past each bucket's size) and
    whether each instance's factorization succeeded.
    """
    B, M = g.shape
    nE = AE.shape[1]
    w = g.new_zeros(B, M + nE)
    solved = torch.zeros(B, dtype=torch.bool, device=g.device)
    keys = (counts + BUCKET_ROWS - 1) // BUCKET_ROWS if BUCKET_ROWS > 0 else torch.zeros_like(counts)
    for key in torch.unique(keys).tolist():
        idx = (keys == key).nonzero().squeeze(1)
        n = int(counts[idx].max())
        Kb, gb = K[idx], g[idx]
        if n:
            AEb, Eb = AE[idx, :n], E[idx, :n]
            J = torch.cat((torch.cat((Kb, -AEb.transpose(1, 2)), 2), torch.cat((AEb, torch.diag_embed(Eb)), 2)), 1)
            rhs = torch.cat((gb, gb.new_zeros(gb.shape[0], n)), 1)
        else:
            J, rhs = Kb, gb
        # a system with a non-finite entry (an instance whose solve diverged) is replaced by the
        # identity before the factorization: LAPACK may return invalid pivots for it, which
        # would make lu_solve raise for the whole batch; it is reported as not solved
        finite = torch.isfinite(J).flatten(1).all(-1) & torch.isfinite(rhs).all(-1)
        if not finite.all():
            eye = torch.eye(J.shape[-1], dtype=J.dtype, device=J.device).expand_as(J)
            J = torch.where(finite[:, None, None], J, eye)
            rhs = torch.where(finite[:, None], rhs, torch.zeros_like(rhs))
        LU, piv, info = torch.linalg.lu_factor_ex(J)
        w[idx, :M + n] = torch.linalg.lu_solve(LU, piv, rhs[..., None], adjoint=True).squeeze(-1)
        solved[idx] = (info == 0) & finite
    return w, solved


class _ImplicitSolution(torch.autograd.Function):
    @staticmethod
    def forward(ctx, theta, x0, U, payload):
        ctx.payload = payload
        return U.clone()

    @staticmethod
    def backward(ctx, gU):
        game, theta, x0, U, s, lam, ok = ctx.payload
        need_theta, need_x0 = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        st = game.structure
        B, M, T, nc = U.shape[0], st.M, st.T, st.nc_stage
        g = torch.where(ok[:, None], gU.to(U.dtype), torch.zeros_like(gU, dtype=U.dtype))
        active = lam > CONDENSE_BELOW * s  # (B, NC): strongly active rows keep their multiplier
        D = torch.where(active, torch.zeros_like(s), lam / s)
        # one evaluation serves both: its Hessians (no graph needed) build the system, and its
        # gradient and constraints (recorded) are differentiated for the vector-Jacobian product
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
            w, solved = _bordered_adjoint_solve(K, AE, E, g, counts)
            good = ok & solved & torch.isfinite(w).all(-1)
            w = torch.where(good[:, None], w, torch.zeros_like(w))
        wU = w[:, :M]
        with torch.enable_grad():
            obj = (wU * lin.G).sum()
            if nc:
                c = lin.c.reshape(B, st.NC)
                # sensitivities and constraint Jacobians held constant: the detached view built above
                phi_c = assembly.project(st, lin0, assembly.constraint_transpose(st, lin0, (D * c).view(B, T, nc)))
                obj = obj + (wU * phi_c).sum()
                if nE:
                    obj = obj + (w[:, M:] * (c.gather(1, order) * valid)).sum()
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
