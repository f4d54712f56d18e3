"""Implicit gradients of the equilibrium with respect to ``theta`` and ``x0``.

At a solution ``(U*, s*, lam*)`` of the barrier-perturbed KKT system (barrier ``mu`` at its
final, tiny value), eliminating ``ds`` and ``dlam`` exactly as in the forward Newton step gives

    K dU = -(dPhi/dtheta) dtheta,   Phi(theta, x0) = G(U*, lam*; theta, x0) + A*^T D* c(U*; theta, x0)

with ``K = dG/dU + A^T D A`` the condensed Newton matrix at the solution, ``D = lam / s`` and
``A*`` held fixed. The vector-Jacobian product of an upstream gradient ``g = dL/dU*`` is

    v = K^{-T} g   (one ``lu_solve(..., adjoint=True)`` with the LU stored by the forward pass)
    dL/dtheta = -v^T dPhi/dtheta,   dL/dx0 = -v^T dPhi/dx0   (one autograd call through Phi)

Behaviour at constraints: a strongly active constraint (``lam >> s``) has a huge ``D`` and
its linearization is held fixed, so the solution slides along it; an inactive one
(``lam << s``) is ignored. A weakly active constraint (both near zero, ``lam ~ s ~ sqrt(mu)``)
gets a smooth blend of the two one-sided derivatives: these are the derivatives of the
barrier-smoothed solution, exact for it and within O(sqrt(mu)) of a one-sided derivative of
the unsmoothed one. ``tests/solver/test_gradients.py`` checks them with ``gradcheck``.

Instances that did not converge get zero gradient (their factorization is not a solution's);
callers see them in ``GameSolution.status`` and should mask them out of losses.
"""
from __future__ import annotations

import torch

from . import assembly
from .result import Status

Tensor = torch.Tensor


class _ImplicitSolution(torch.autograd.Function):
    @staticmethod
    def forward(ctx, theta, x0, U, payload):
        ctx.payload = payload
        return U.clone()

    @staticmethod
    def backward(ctx, gU):
        game, theta, x0, U, s, lam, ok, factors = ctx.payload
        st = game.structure
        B = U.shape[0]
        g = torch.where(ok[:, None], gU.to(U.dtype), torch.zeros_like(gU, dtype=U.dtype))
        v = torch.linalg.lu_solve(factors.LU, factors.pivots, g[..., None], adjoint=True).squeeze(-1)
        v = torch.where(ok[:, None] & torch.isfinite(v), v, torch.zeros_like(v))
        with torch.enable_grad():
            th = theta.detach().to(U.dtype).requires_grad_(ctx.needs_input_grad[0])
            x = x0.detach().to(U.dtype).requires_grad_(ctx.needs_input_grad[1])
            T, nc = st.T, st.nc_stage
            lin = assembly.evaluate(st, x, th, U, lam.view(B, T, nc), s.view(B, T, nc), hessians=False)
            phi = lin.G
            if nc:
                D = (lam / s).view(B, T, nc)
                fixed = lin.detached()
                phi = phi + assembly.project(st, fixed, assembly.constraint_transpose(st, fixed, D * lin.c))
            wrt = [t for t, need in ((th, ctx.needs_input_grad[0]), (x, ctx.needs_input_grad[1])) if need]
            grads = torch.autograd.grad((v * phi).sum(), wrt, allow_unused=True)
        grads = [torch.zeros_like(w) if gr is None else -gr for w, gr in zip(wrt, grads)]
        out_theta = grads.pop(0).to(theta.dtype) if ctx.needs_input_grad[0] else None
        out_x0 = grads.pop(0).to(x0.dtype) if ctx.needs_input_grad[1] else None
        return out_theta, out_x0, None, None


def attach_implicit_gradients(game, theta, x0, U, s, lam, status, factors) -> Tensor:
    """``U`` as a differentiable function of ``theta`` and ``x0`` (identity in the forward)."""
    ok = status <= Status.CONVERGED_AFTER_RETRY
    payload = (game, theta.detach(), x0.detach(), U, s, lam, ok, factors)
    return _ImplicitSolution.apply(theta, x0, U, payload)
