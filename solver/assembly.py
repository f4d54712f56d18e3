"""Linearization of the open-loop Nash KKT conditions in the shooting formulation.

For free controls ``U: (B, M)`` and constraint multipliers ``lam: (B, T, nc)`` this module
evaluates, batched over the B games,

- the game gradient ``G(U, lam)``: row ``j`` is ``d L_{owner(j)} / d U_j`` with the player's
  Lagrangian ``L_p = J_p - sum lam . c`` over the constraints the player owns;
- the constraint values ``c(U)``, their Jacobian rows ``A = dc/dU`` and products with ``A``
  and ``A^T``;
- on request, the per-stage pieces of the condensed Newton matrix
  ``K = dG/dU + A_own^T diag(lam / s) A`` (``newton.py`` assembles it).

Everything is built from per-stage pieces batched over ``(B, T)``:

- rollouts ``x^b_t`` and dynamics Jacobians ``A_t, B_t`` per body (bodies with the same model
  are stacked into one batch);
- sensitivities ``S_{t+1} = A_t S_t + B_t E_t`` (``S_t = dx_t / du``, ``E_t`` selects
  ``u_t``), so that the stage variables move as ``W_t = [S_{t+1}; E_t]``. ``W`` is never
  materialized: products with its selection part ``E`` are scatters;
- per player the stage gradient ``q_t`` and Hessian ``Q_t`` of the Lagrangian over the few
  stage variables it touches (its *support*), with the barrier term ``C^T D C`` folded in.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .game import GameStructure

Tensor = torch.Tensor


class _Cache:
    """Device copies of the structure's index lists, made once per (structure, device)."""

    def __init__(self, device):
        self.device = device
        self._t: dict = {}

    def __call__(self, key, values) -> Tensor:
        """Index tensor for ``key``; ``values`` (a list, or a callable making one) on a miss."""
        t = self._t.get(key)
        if t is None:
            t = self._t[key] = torch.as_tensor(values() if callable(values) else values, dtype=torch.long, device=self.device)
        return t

    def value(self, key, make):
        """Any per-(structure, device) constant: ``make()`` on the first call for ``key``."""
        if key not in self._t:
            self._t[key] = make()
        return self._t[key]


def _cache(struct: GameStructure, device) -> _Cache:
    key = ("assembly-cache", str(device))
    c = struct._device_cache.get(key)
    if c is None:
        c = struct._device_cache[key] = _Cache(device)
    return c


@dataclass
class Rollout:
    xs: list[Tensor]  # per body (B, T+1, n_b)
    us: list[Tensor]  # per body (B, T, m_b)


def body_controls(struct: GameStructure, U: Tensor) -> list[Tensor]:
    B, T = U.shape[0], struct.T
    cache = _cache(struct, U.device)
    return [U[:, cache(("ctrl", b), struct.ctrl_index[b])].view(B, T, struct.m[b]) for b in range(len(struct.m))]


def rollout(struct: GameStructure, x0: Tensor, U: Tensor) -> Rollout:
    """Per-body state trajectories from joint initial states ``x0: (B, n_total)``."""
    us = body_controls(struct, U)
    xs: list[Tensor | None] = [None] * len(us)
    B = x0.shape[0]
    for group in struct.groups:
        dyn = struct.dynamics[group[0]]
        x = torch.cat([x0[:, struct.xoff[b] : struct.xoff[b + 1]] for b in group], 0)
        u = torch.cat([us[b] for b in group], 0)
        traj = dyn.rollout(x, u)
        for j, b in enumerate(group):
            xs[b] = traj[j * B : (j + 1) * B]
    return Rollout(xs, us)  # type: ignore[arg-type]


def joint_states(struct: GameStructure, ro: Rollout) -> Tensor:
    return torch.cat(ro.xs, -1)


def joint_controls(struct: GameStructure, ro: Rollout) -> Tensor:
    return torch.cat(ro.us, -1)


def stage_vector(struct: GameStructure, ro: Rollout) -> Tensor:
    """Joint stage vectors ``z_t = (x^b_{t+1}, u^b_t)_b``: ``(B, T, D)``."""
    return torch.cat([torch.cat((ro.xs[b][:, 1:], ro.us[b]), -1) for b in range(len(struct.n))], -1)


@dataclass
class Linearization:
    G: Tensor  # (B, M)
    c: Tensor  # (B, T, nc)
    S: list[Tensor]  # per body (B, T, n_b, T m_b): S[:, t] = dx_{t+1} / du^b
    A: list[Tensor]  # per body stage dynamics Jacobians (B, T, n_b, n_b)
    jac: dict  # nonlinear constraint entry -> Jacobian (B, T, size, k_in)
    q: list[Tensor]  # per player stage gradient of the Lagrangian over its support (B, T, d_p)
    Q: list[Tensor] | None  # per player stage Hessian of the Lagrangian incl. barrier (B, T, d_p, d_p)
    rollout: Rollout
    rows: dict = field(default_factory=dict)  # cache of gathered sensitivity rows

    def state_rows(self, b: int, rows: tuple[int, ...], prev: bool = False) -> Tensor:
        """``S_{t+1}[rows]`` (or ``S_t[rows]`` if ``prev``) for ``t = 0..T-1``: ``(B, T, r, Tm)``."""
        key = (b, rows, prev)
        out = self.rows.get(key)
        if out is None:
            S = self.S[b]
            lo, hi = rows[0], rows[-1] + 1
            out = S[:, :, lo:hi] if hi - lo == len(rows) else S[:, :, list(rows)]
            if prev:  # S_t = S_{(t-1)+1}, with S_0 = 0
                out = torch.cat((torch.zeros_like(out[:, :1]), out[:, :-1]), 1)
            self.rows[key] = out = out.contiguous()
        return out

    def subset(self, idx: Tensor) -> Linearization:
        """The same linearization restricted to the batch rows ``idx``."""
        ro = Rollout([x[idx] for x in self.rollout.xs], [u[idx] for u in self.rollout.us])
        return Linearization(
            self.G[idx], self.c[idx], [s[idx] for s in self.S], [a[idx] for a in self.A],
            {k: j[idx] for k, j in self.jac.items()}, [q[idx] for q in self.q],
            None if self.Q is None else [Q[idx] for Q in self.Q], ro, {k: v[idx] for k, v in self.rows.items()},
        )

    def detached(self) -> Linearization:
        """Sensitivities and constraint Jacobians held constant (for the implicit backward)."""
        return Linearization(self.G, self.c, [s.detach() for s in self.S], self.A,
                             {k: j.detach() for k, j in self.jac.items()}, self.q, self.Q, self.rollout)


def _sensitivities(struct, ro: Rollout):
    """Per body: S ``(B, T, n, Tm)`` (``dx_{t+1}/du``) and the stage Jacobians ``A_t: (B, T, n, n)``."""
    T = struct.T
    S_all, A_all = [None] * len(struct.n), [None] * len(struct.n)
    B = ro.xs[0].shape[0]
    for group in struct.groups:
        dyn = struct.dynamics[group[0]]
        _n, _m = dyn.state_dim, dyn.control_dim
        x = torch.cat([ro.xs[b] for b in group], 0)
        u = torch.cat([ro.us[b] for b in group], 0)
        A, Bm = dyn.jacobians(x[:, :T], u)  # (GB, T, n, n), (GB, T, n, m)
        S = dyn.sensitivities(A, Bm)
        for j, b in enumerate(group):
            S_all[b], A_all[b] = S[j * B : (j + 1) * B], A[j * B : (j + 1) * B]
    return S_all, A_all


def constraint_values(struct: GameStructure, z: Tensor, theta: Tensor):
    """Per-stage constraint values ``(B, T, nc)`` and the Jacobians of the nonlinear entries.

    Linear entries are one matrix product over the stage vector; the Jacobians are a dict
    ``entry index -> (B, T, size, k_in)`` for the nonlinear entries only.
    """
    cache = _cache(struct, z.device)
    c = z @ struct.const("linear_A", struct.linear_A, z).T + struct.const("linear_b", struct.linear_b, z)
    jacs = {}
    for ei in struct.nonlinear:
        e = struct.constraints[ei]
        ce, J = e.term.evaluate(z[..., cache(("cin", ei), e.inputs)], theta)
        c = torch.cat((c[..., : e.offset], ce, c[..., e.offset + e.term.size :]), -1)
        jacs[ei] = J
    return c, jacs


def _split(local: list[int], n: int) -> tuple[tuple[int, ...], tuple[int, ...], int]:
    """Local stage indices -> (state rows, control rows relative to u, number of state rows)."""
    xr = tuple(i for i in local if i < n)
    ur = tuple(i - n for i in local if i >= n)
    return xr, ur, len(xr)


def _add_rows(out4: Tensor, Y: Tensor, ur, mr: int) -> None:
    if len(ur) == mr:
        out4 += Y
    else:
        for i, r in enumerate(ur):
            out4[:, :, r] += Y[:, :, i]


def evaluate(
    struct: GameStructure,
    x0: Tensor,
    theta: Tensor,
    U: Tensor,
    lam: Tensor,
    s: Tensor | None = None,
    hessians: bool = True,
    D: Tensor | None = None,
) -> Linearization:
    """Gradient ``G``, constraints ``c`` and the per-stage pieces of the Newton matrix.

    Shapes: ``x0: (B, n_total)``, ``theta: (B, p)``, ``U: (B, M)``, ``lam, s: (B, T, nc)``.
    With ``hessians`` (and ``s``) the players' stage Hessians ``Q`` (with the barrier term
    ``C^T diag(D) C``, ``D = lam / s`` unless given) are kept for ``newton_matrix``.
    """
    B, T, M = U.shape[0], struct.T, struct.M
    cache = _cache(struct, U.device)
    ro = rollout(struct, x0, U)
    S, Astage = _sensitivities(struct, ro)
    z = stage_vector(struct, ro)
    c, jacs = constraint_values(struct, z, theta)
    hessians = hessians and (s is not None or D is not None)
    if hessians and D is None:
        D = lam / s
    lin = Linearization(U.new_zeros(B, M), c, S, Astage, jacs, [], [] if hessians else None, ro)

    for pi, ps in enumerate(struct.players):
        d = len(ps.support)
        q = z.new_zeros(B, T, d)
        Q = z.new_zeros(B, T, d * d) if hessians else None
        for ti, pl in enumerate(ps.costs):
            pos = cache(("pos", pi, ti), pl.positions)
            _, g, H = pl.term.derivatives(z[..., cache(("in", pi, ti), pl.inputs)], theta)
            q.index_add_(2, pos, g)
            if hessians:
                Q.index_add_(2, cache(("qpos", pi, ti), lambda: _flat(pl.positions, d)), H.reshape(B, T, -1))
        # linear constraints, all at once
        q = q - lam @ struct.const(("lin_A", pi), ps.lin_A, z)
        if hessians:
            Q = Q + D @ struct.const(("lin_AA", pi), ps.lin_AA, z)
        for ei, positions in ps.constraints:  # nonlinear ones
            e = struct.constraints[ei]
            J = jacs[ei]
            sl = slice(e.offset, e.offset + e.term.size)
            le = lam[..., sl]
            q.index_add_(2, cache(("pos", pi, "c", ei), positions), -(J * le[..., None]).sum(-2))
            if hessians:
                H = torch.einsum("btck,btc,btcl->btkl", J, D[..., sl], J)
                H = H - e.term.contract_hessian(z[..., cache(("cin", ei), e.inputs)], theta, le)
                Q.index_add_(2, cache(("qpos", pi, "c", ei), lambda: _flat(positions, d)), H.reshape(B, T, -1))
        lin.q.append(q)
        if hessians:
            lin.Q.append(Q.view(B, T, d, d))
        _project_player(struct, cache, pi, q, lin, lin.G)
    return lin


def _flat(positions: list[int], d: int) -> list[int]:
    return [i * d + j for i in positions for j in positions]


def _project_player(struct, cache, pi, q: Tensor, lin: Linearization, out: Tensor) -> None:
    """``out[:, own controls] += sum_t W_t^T q_t`` for the player's own bodies."""
    B, T = q.shape[:2]
    ps = struct.players[pi]
    for b in ps.own_bodies:
        tpos, tloc = ps.own_touched[b]
        if not tpos:
            continue
        xr, ur, nx = _split(tloc, struct.n[b])
        g = q[:, :, cache(("tpos", pi, b), tpos)]
        m = struct.m[b]
        Gb = q.new_zeros(B, T, m)
        if ur:
            _add_rows(Gb[..., None], g[..., nx:, None], ur, m)
        Gb = Gb.reshape(B, T * m)
        if nx:
            Sr = lin.state_rows(b, xr)
            Gb = Gb + (Sr.reshape(B, T * nx, -1).transpose(1, 2) @ g[..., :nx].reshape(B, T * nx, 1)).squeeze(-1)
        out.index_add_(1, cache(("ctrl", b), struct.ctrl_index[b]), Gb)


def project(struct: GameStructure, lin: Linearization, stage_vectors: list[Tensor]) -> Tensor:
    """``sum_t W_t^T v_t`` into the unknowns, for per-player support vectors ``v_p: (B, T, d_p)``."""
    B = stage_vectors[0].shape[0]
    out = stage_vectors[0].new_zeros(B, struct.M)
    cache = _cache(struct, out.device)
    for pi, v in enumerate(stage_vectors):
        _project_player(struct, cache, pi, v, lin, out)
    return out


def constraint_transpose(struct: GameStructure, lin: Linearization, v: Tensor) -> list[Tensor]:
    """Per player, the support vector ``sum over owned constraints of C^T v`` (``v: (B, T, nc)``)."""
    cache = _cache(struct, v.device)
    out = []
    for pi, ps in enumerate(struct.players):
        acc = v @ struct.const(("lin_A", pi), ps.lin_A, v)
        for ei, positions in ps.constraints:
            e = struct.constraints[ei]
            J = lin.jac[ei]
            acc.index_add_(2, cache(("pos", pi, "c", ei), positions), (J * v[..., e.offset : e.offset + e.term.size, None]).sum(-2))
        out.append(acc)
    return out


def constraint_jvp(struct: GameStructure, lin: Linearization, dU: Tensor) -> Tensor:
    """``A dU`` as ``(B, T, nc)``: the first-order change of the constraints."""
    B, T = dU.shape[0], struct.T
    cache = _cache(struct, dU.device)
    parts = []
    for b in range(len(struct.n)):
        du = dU[:, cache(("ctrl", b), struct.ctrl_index[b])]
        dx = torch.bmm(lin.S[b].reshape(B, T * struct.n[b], -1), du[..., None]).view(B, T, struct.n[b])
        parts += [dx, du.view(B, T, struct.m[b])]
    dz = torch.cat(parts, -1)
    dc = dz @ struct.const("linear_A", struct.linear_A, dz).T
    for ei in struct.nonlinear:
        e = struct.constraints[ei]
        dce = (lin.jac[ei] @ dz[..., cache(("cin", ei), e.inputs), None]).squeeze(-1)
        dc = torch.cat((dc[..., : e.offset], dce, dc[..., e.offset + e.term.size :]), -1)
    return dc


def stage_player_costs(struct: GameStructure, z: Tensor, theta: Tensor) -> Tensor:
    """Every player's stage costs ``(B, T, N)`` at stage vectors ``z: (B, T, D)``."""
    cache = _cache(struct, z.device)
    out = []
    for pi, ps in enumerate(struct.players):
        J = z.new_zeros(z.shape[:2])
        for ti, pl in enumerate(ps.costs):
            J = J + pl.term.value(z[..., cache(("in", pi, ti), pl.inputs)], theta)
        out.append(J)
    return torch.stack(out, -1)


def player_costs(struct: GameStructure, x0: Tensor, theta: Tensor, U: Tensor, per_stage: bool = False) -> Tensor:
    """Every player's cost ``J_p``: ``(B, N)``, or ``(B, T, N)`` stage by stage."""
    J = stage_player_costs(struct, stage_vector(struct, rollout(struct, x0, U)), theta)
    return J if per_stage else J.sum(1)


def _row_terms(struct: GameStructure) -> tuple[Tensor, Tensor]:
    """Per stage constraint row ``c``: the stage-vector entries it reads ``(nc, P)`` and their
    constant coefficients ``(nc, P)`` (linear rows; 0 for nonlinear rows and padding). Every
    row reads few entries (a box constraint one, a nonlinear term its inputs), so a row of
    ``A`` is a short sum of rows of ``dz = dz_t / dU``."""
    key = ("row-terms",)
    cached = struct._device_cache.get(key)
    if cached is not None:
        return cached
    nc = struct.nc_stage
    reads = [[int(d) for d in struct.linear_A[c].nonzero().flatten()] for c in range(nc)]
    for ei in struct.nonlinear:
        e = struct.constraints[ei]
        for c in range(e.offset, e.offset + e.term.size):
            reads[c] = list(e.inputs)
    P = max(1, *(len(r) for r in reads))
    idx = torch.zeros(nc, P, dtype=torch.long)
    coef = torch.zeros(nc, P, dtype=torch.float64)
    for c, r in enumerate(reads):
        idx[c, : len(r)] = torch.as_tensor(r, dtype=torch.long)
        coef[c, : len(r)] = struct.linear_A[c, r]
    struct._device_cache[key] = (idx, coef)
    return idx, coef


def constraint_jacobian(struct: GameStructure, lin: Linearization, rows: Tensor | None = None) -> Tensor:
    """``A = dc/dU`` as ``(B, T, nc, M)``, or only the rows ``rows (B, k)`` (flat indices
    ``t * nc + c``) as ``(B, k, M)``.

    Each requested row is the short sum ``sum_p coef_p dz_t[d_p] / dU`` over the few stage
    entries ``d_p`` it reads (``_row_terms``; nonlinear rows take their coefficients from the
    constraint Jacobians): a state entry contributes its sensitivity row ``S^b_{t+1}[i]``, a
    control entry a unit column. Only the requested rows are gathered; the stage vectors'
    full derivative ``(B, T, D, M)`` is never formed.
    """
    B, T, M, nc = lin.G.shape[0], struct.T, struct.M, struct.nc_stage
    cache = _cache(struct, lin.G.device)
    full = rows is None
    if full:
        rows = torch.arange(T * nc, device=lin.G.device).expand(B, -1)
    k = rows.shape[1]
    idx, coef = _row_terms(struct)
    idx, coef = idx.to(rows.device), coef.to(lin.G)
    t, c = rows // nc, rows % nc
    bi = torch.arange(B, device=rows.device)[:, None]
    w = coef[c]  # (B, k, P)
    for ei in struct.nonlinear:
        e = struct.constraints[ei]
        inside = (c >= e.offset) & (c < e.offset + e.term.size)
        J = lin.jac[ei][bi, t, (c - e.offset).clamp(0, e.term.size - 1)]  # (B, k, k_in)
        w = torch.cat((torch.where(inside[..., None], J, w[..., : J.shape[-1]]), w[..., J.shape[-1] :]), -1)
    d = idx[c]  # (B, k, P)
    A = lin.G.new_zeros(B, k, M)
    for b in range(len(struct.n)):
        n, m, o = struct.n[b], struct.m[b], struct.zoff[b]
        ci = cache(("ctrl", b), struct.ctrl_index[b])
        is_x = (d >= o) & (d < o + n)
        if bool(is_x.any()):
            Sb = lin.S[b].reshape(B, T * n, T * m)
            r = t[..., None] * n + (d - o).clamp(0, n - 1)  # (B, k, P): row of S^b_{t+1}[i]
            local = sum((w[..., p] * is_x[..., p])[..., None] * Sb[bi, r[..., p]]
                        for p in range(d.shape[-1]) if bool(is_x[..., p].any()))
            rng = struct.ctrl_range[b]
            if rng is None:
                A.index_add_(2, ci, local)
            else:
                A[..., rng[0] : rng[1]] += local
        is_u = (d >= o + n) & (d < o + n + m)
        if bool(is_u.any()):
            col = ci[t[..., None] * m + (d - o - n).clamp(0, m - 1)]  # (B, k, P)
            A.scatter_add_(2, col, w * is_u)
    return A.view(B, T, nc, M) if full else A
