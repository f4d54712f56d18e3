"""The condensed Newton matrix ``K = dG/dU + A_own^T diag(lam / s) A`` from the per-stage
pieces of ``assembly.evaluate``, batched over the B games.

Rows of player p's own body b, columns of body b' (the player's structure's ``Block`` objects):

- a *diagonal* block (``b' = b``) is ``sum_t W_t^T Qc_t W_t`` with one stage matrix
  ``W_t = [S_{t+1}[xr]; S_t[hx]; E_t[u]] (d, T m)``: the sensitivity rows of the states the
  player's terms touch, those of the states that enter the dynamics nonlinearly (the previous
  stage's, for the rollout curvature) and unit rows selecting the controls. ``Qc_t`` holds the
  player's stage Hessian on the first and last groups and the rollout curvature
  ``sum_k p_{t+1,k} d2 f_k(x_t, u_t)`` (costate ``p_{t+1} = q_{x,t} + A_{t+1}^T p_{t+2}``, on
  the dynamics' ``hessian_support``) on the last two. So the whole block is one batch of small
  products ``Qc_t W_t`` and one batched matmul; ``W`` is materialized (the unit rows are a
  constant), which costs a copy of the sensitivity rows but saves every scatter;
- an *off-diagonal* block (a term coupling two bodies, e.g. a collision constraint) is
  ``sum_t W^b_t[rows]^T Q_t[rows, cols] W^b'_t[cols]`` (``block_product``: one batched matmul
  for the state rows, scatters for the control rows).
"""
from __future__ import annotations

from dataclasses import dataclass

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
            br, bc = blk.row_body, blk.col_body
            if br == bc:
                layout = _diagonal_layout(struct, cache, pi, blk_i)
                if layout is not None:
                    with _KBlock(struct, K, br, br) as out:
                        _diagonal_block(struct, cache, pi, blk_i, layout, Q, lin, out)
                continue
            if not blk.rows_pos:
                continue
            xr, ur, _ = _split(blk.rows_local, struct.n[br])
            xc, uc, _ = _split(blk.cols_local, struct.n[bc])
            Qb = Q[:, :, cache(("rp", pi, blk_i), blk.rows_pos)][:, :, :, cache(("cp", pi, blk_i), blk.cols_pos)]
            with _KBlock(struct, K, br, bc) as out:
                block_product(lin.state_rows(br, xr) if xr else None, ur, lin.state_rows(bc, xc) if xc else None, uc,
                              Qb, struct.m[br], struct.m[bc], out)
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
        P = stage_products(Q[:, :, :, :nxc], Sc)  # (B, T, xr + |ur|, Tmc)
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


def stage_products(Q: Tensor, S: Tensor) -> Tensor:
    """``Q_t S_t`` for every batch entry and stage: ``(B, T, i, j) x (B, T, j, k)``. For inner
    sizes up to 2 as broadcast products (the batched matmul of such tiny matrices is slower on
    CPU, measured in ``docs/benchmarks.md``)."""
    j = Q.shape[-1]
    if j > 2:
        return Q @ S
    out = Q[..., :, 0, None] * S[..., 0, None, :]
    for k in range(1, j):
        out = out + Q[..., :, k, None] * S[..., k, None, :]
    return out


def _add_cols(out4: Tensor, X: Tensor, uc, mc: int) -> None:
    if len(uc) == mc:
        out4 += X
    else:
        for j, c in enumerate(uc):
            out4[..., c] += X[..., j]


@dataclass(frozen=True)
class _DiagonalLayout:
    """Where the pieces of a diagonal block sit in its stage matrix ``W_t`` (see the module
    docstring): ``xr`` / ``hx`` the state rows (next / previous stage), ``u`` the control rows,
    ``flat_q`` / ``flat_r`` the flat ``(d, d)`` positions of the player's Hessian block and of
    the rollout curvature, ``E`` the constant unit rows ``(T, |u|, T m)``."""

    xr: tuple[int, ...]
    hx: tuple[int, ...]
    u: list[int]
    flat_q: Tensor
    flat_r: Tensor
    E: Tensor
    d: int


def _diagonal_layout(struct: GameStructure, cache, pi: int, blk_i: int) -> _DiagonalLayout | None:
    """The layout of diagonal block ``blk_i`` of player ``pi`` (``None``: the block is empty),
    made once per structure and device."""
    return cache.value(("diag-layout", pi, blk_i), lambda: _make_layout(struct, pi, blk_i, cache.device))


def _make_layout(struct: GameStructure, pi: int, blk_i: int, device) -> _DiagonalLayout | None:
    blk = struct.players[pi].blocks[blk_i]
    b = blk.row_body
    n, m, T = struct.n[b], struct.m[b], struct.T
    dyn = struct.dynamics[b]
    xr, ur, _ = _split(blk.rows_local, n)
    hx, hu, _ = ((), (), 0) if dyn.is_linear else _split(list(dyn.hessian_support), n)
    u = sorted(set(ur) | set(hu))
    if not (xr or ur or hx or hu):
        return None
    d = len(xr) + len(hx) + len(u)
    upos = {c: len(xr) + len(hx) + i for i, c in enumerate(u)}
    pos_q = list(range(len(xr))) + [upos[c] for c in ur]
    pos_r = [len(xr) + i for i in range(len(hx))] + [upos[c] for c in hu]
    E = torch.zeros(T, len(u), T * m, dtype=torch.float64)
    for t in range(T):
        for j, c in enumerate(u):
            E[t, j, t * m + c] = 1.0
    flat = lambda pos: torch.as_tensor([i * d + j for i in pos for j in pos], dtype=torch.long, device=device)  # noqa: E731
    return _DiagonalLayout(tuple(xr), tuple(hx), u, flat(pos_q), flat(pos_r), E.to(device), d)


def _diagonal_block(struct, cache, pi: int, blk_i: int, L: _DiagonalLayout, Q: Tensor, lin: Linearization,
                    out: Tensor) -> None:
    """``out += sum_t W_t^T Qc_t W_t`` for the diagonal block ``blk_i`` of player ``pi``."""
    blk = struct.players[pi].blocks[blk_i]
    b = blk.row_body
    B, T = Q.shape[:2]
    m = struct.m[b]
    rows = []
    if L.xr:
        rows.append(lin.state_rows(b, L.xr))
    if L.hx:
        rows.append(lin.state_rows(b, L.hx, prev=True))
    if L.u:
        rows.append(L.E.expand(B, T, -1, -1))
    W = torch.cat(rows, 2) if len(rows) > 1 else rows[0]
    Qc = Q.new_zeros(B, T, L.d * L.d)
    if blk.rows_pos:
        Qb = Q[:, :, cache(("rp", pi, blk_i), blk.rows_pos)][:, :, :, cache(("cp", pi, blk_i), blk.cols_pos)]
        Qc.index_add_(2, L.flat_q, Qb.reshape(B, T, -1))
    if L.flat_r.numel():
        Qc.index_add_(2, L.flat_r, _rollout_curvature(struct, cache, pi, b, lin).reshape(B, T, -1))
    P = stage_products(Qc.view(B, T, L.d, L.d), W)
    Wf = W.reshape(B, T * L.d, T * m)
    out += Wf.transpose(1, 2) @ P.reshape(B, T * L.d, T * m)


def _rollout_curvature(struct, cache, pi: int, b: int, lin: Linearization) -> Tensor:
    """``sum_k p_{t+1,k} d2 f_k(x_t, u_t)`` on body ``b``'s ``hessian_support`` for player
    ``pi``'s costates: ``(B, T, h, h)``."""
    q = lin.q[pi]
    B, T = q.shape[:2]
    n = struct.n[b]
    tpos, tloc = struct.players[pi].own_touched[b]
    gx = q.new_zeros(B, T, n)
    xl = [i for i in tloc if i < n]
    if xl:
        gx[:, :, cache(("txl", pi, b), xl)] = q[:, :, cache(("txp", pi, b), [p for p, i in zip(tpos, tloc) if i < n])]
    dyn = struct.dynamics[b]
    P = dyn.costates(lin.A[b], gx)
    return dyn.contract_hessian(lin.rollout.xs[b][:, :T], lin.rollout.us[b], P)
