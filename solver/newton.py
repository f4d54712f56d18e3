"""The condensed Newton matrix ``K = dG/dU + A_own^T diag(lam / s) A`` from the per-stage
pieces of ``assembly.evaluate``, batched over the B games:

- the blocks ``sum_t W^b_t[rows]^T Q_t[rows, cols] W^b'_t[cols]`` (one batched matmul for the
  state rows, scatters for the control rows), added into K at the bodies' control indices;
- the rollout curvature ``sum_t W'_t^T (sum_k p_{t+1,k} d2 f_k) W'_t`` with the costate
  ``p_{t+1} = q_{x,t} + A_{t+1}^T p_{t+2}`` and ``W'_t = [S_t; E_t]``, on the dynamics'
  ``hessian_support`` only.
"""
from __future__ import annotations

import torch

from .assembly import Linearization, _add_rows, _cache, _split
from .game import GameStructure

Tensor = torch.Tensor


def newton_matrix(struct: GameStructure, lin: Linearization) -> Tensor:
    """The condensed Newton matrix ``K: (B, M, M)`` from an ``evaluate(..., hessians=True)``."""
    if lin.Q is None:
        raise ValueError("newton_matrix needs a linearization evaluated with hessians=True and slacks")
    B, _T, M = lin.G.shape[0], struct.T, struct.M
    cache = _cache(struct, lin.G.device)
    K = lin.G.new_zeros(B, M, M)
    for pi, ps in enumerate(struct.players):
        Q = lin.Q[pi]
        for blk_i, blk in enumerate(ps.blocks):
            if not blk.rows_pos:
                continue
            br, bc = blk.row_body, blk.col_body
            xr, ur, _ = _split(blk.rows_local, struct.n[br])
            xc, uc, _ = _split(blk.cols_local, struct.n[bc])
            Qb = Q[:, :, cache(("rp", pi, blk_i), blk.rows_pos)][:, :, :, cache(("cp", pi, blk_i), blk.cols_pos)]
            with _KBlock(struct, K, br, bc) as out:
                block_product(lin.state_rows(br, xr) if xr else None, ur, lin.state_rows(bc, xc) if xc else None, uc,
                              Qb, struct.m[br], struct.m[bc], out)
        for b in ps.own_bodies:
            if struct.dynamics[b].is_linear:
                continue
            with _KBlock(struct, K, b, b) as out:
                _rollout_curvature(struct, cache, pi, b, lin.q[pi], lin, lin.A[b], out)
    return K


class _KBlock:
    """The block of K for (rows of body b, columns of body b2), to accumulate into.

    A view of K when both bodies' controls are contiguous unknowns (every game without shared
    controls); otherwise a buffer that is scattered into K on exit.
    """

    def __init__(self, struct: GameStructure, K: Tensor, b: int, b2: int):
        self.struct, self.K, self.b, self.b2 = struct, K, b, b2
        r, c = struct.ctrl_range[b], struct.ctrl_range[b2]
        self.view = K[:, r[0] : r[1], c[0] : c[1]] if (r and c) else None

    def __enter__(self) -> Tensor:
        if self.view is not None:
            return self.view
        st = self.struct
        self.buf = self.K.new_zeros(self.K.shape[0], st.T * st.m[self.b], st.T * st.m[self.b2])
        return self.buf

    def __exit__(self, *exc):
        if self.view is None and exc[0] is None:
            B, M = self.K.shape[0], self.struct.M
            idx = self.struct.index(("kflat", self.b, self.b2), self.K.device)
            self.K.view(B, M * M).index_add_(1, idx, self.buf.reshape(B, -1))
        return False


def block_product(Sr: Tensor | None, ur, Sc: Tensor | None, uc, Q: Tensor, mr: int, mc: int, out: Tensor) -> None:
    """``out += sum_t [Sr_t; E_t[ur]]^T Q_t [Sc_t; E_t[uc]]``.

    ``Sr: (B, T, xr, T mr)`` state-row sensitivities (``None`` if no state rows), ``ur`` the
    control rows (indices into ``u``); likewise for the columns. ``Q: (B, T, xr+|ur|, xc+|uc|)``.
    ``out: (B, T mr, T mc)``.
    """
    B, T = Q.shape[:2]
    nxr = 0 if Sr is None else Sr.shape[2]
    nxc = 0 if Sc is None else Sc.shape[2]
    if nxc:
        # one batch of small products for the state columns: rows of Q times S_c
        P = torch.einsum("btij,btjk->btik", Q[:, :, :, :nxc], Sc)  # (B, T, xr + |ur|, Tmc)
        if nxr:
            out += Sr.reshape(B, T * nxr, -1).transpose(1, 2) @ P[:, :, :nxr].reshape(B, T * nxr, -1)
        if ur:
            _add_rows(out.view(B, T, mr, T * mc), P[:, :, nxr:], ur, mr)
    if nxr and uc:
        X = torch.einsum("btji,btjk->bitk", Sr, Q[:, :, :nxr, nxc:])  # (B, Tmr, T, |uc|): column block t
        _add_cols(out.view(B, T * mr, T, mc), X, uc, mc)
    if ur and uc:
        diag = torch.diagonal(out.view(B, T, mr, T, mc), dim1=1, dim2=3)  # (B, mr, mc, T) view
        Quu = Q[:, :, nxr:, nxc:].permute(0, 2, 3, 1)
        if len(ur) == mr and len(uc) == mc:
            diag += Quu
        else:
            for i, r in enumerate(ur):
                for j, c in enumerate(uc):
                    diag[:, r, c] += Quu[:, i, j]


def _add_cols(out4: Tensor, X: Tensor, uc, mc: int) -> None:
    if len(uc) == mc:
        out4 += X
    else:
        for j, c in enumerate(uc):
            out4[..., c] += X[..., j]


def _rollout_curvature(struct, cache, pi, b, q: Tensor, lin: Linearization, Astage: Tensor, out: Tensor) -> None:
    """``out += sum_t W'_t^T (sum_k p_{t+1,k} d2 f_k(x_t, u_t)) W'_t`` for body ``b`` of player ``pi``."""
    B, T = q.shape[:2]
    n, m = struct.n[b], struct.m[b]
    ps = struct.players[pi]
    tpos, tloc = ps.own_touched[b]
    gx = q.new_zeros(B, T, n)
    xl = [i for i in tloc if i < n]
    if xl:
        gx[:, :, cache(("txl", pi, b), xl)] = q[:, :, cache(("txp", pi, b), [p for p, i in zip(tpos, tloc) if i < n])]
    dyn = struct.dynamics[b]
    P = dyn.costates(Astage, gx)
    R = dyn.contract_hessian(lin.rollout.xs[b][:, :T], lin.rollout.us[b], P)  # (B, T, h, h)
    xr, ur, _ = _split(list(dyn.hessian_support), n)
    Sp = lin.state_rows(b, xr, prev=True) if xr else None
    block_product(Sp, ur, Sp, ur, R, m, m, out)
