"""The game description: bodies, players, costs, constraints, parameters.

A ``TrajectoryGame`` is plain data. Notation (used throughout ``solver/``):

- horizon ``T``; stage ``t = 0 .. T-1`` applies control ``u_t`` and reaches state ``x_{t+1}``;
- *bodies* ``b`` are dynamical systems (a vehicle, or one branch of a vehicle's contingency
  plan) with state ``x^b`` (``n_b``) and control ``u^b`` (``m_b``) and private constraints
  ``c^b(x^b_{t+1}, u^b_t; theta) >= 0`` (the dynamics' finite bounds are added automatically);
- *players* ``p`` choose the controls of the bodies they own and minimize
  ``J_p = sum_t l_p(z_t; theta)``, a sum of cost terms over the joint stage vector ``z_t``;
- *shared constraints* couple several bodies; their multipliers enter the Lagrangian of every
  player owning one of those bodies (a variational equilibrium);
- *shared controls*: body ``b`` may reuse the first ``steps`` controls of another body of the
  same player (the robot's shared plan before the branching time of a contingency game).

The unknowns of the solver are the free controls ``U`` (every body's controls, minus the shared
ones); each body's states are a rollout of its own controls from ``x0``.
``TrajectoryGame.from_players`` builds the common case of one body per player.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from .constraints import ConstraintTerm, Linear, box
from .costs import CostTerm
from .dynamics import Dynamics, ProductDynamics
from .parameters import ParameterLayout
from .terms import Var


@dataclass(frozen=True)
class Body:
    name: str
    dynamics: Dynamics
    constraints: tuple[ConstraintTerm, ...] = ()


@dataclass(frozen=True)
class Player:
    name: str
    bodies: tuple[int, ...]
    costs: tuple[CostTerm, ...]


@dataclass(frozen=True)
class SharedControls:
    """Body ``body`` applies body ``source``'s controls ``u_0 .. u_{steps-1}``."""

    body: int
    source: int
    steps: int


@dataclass(frozen=True)
class PlayerSpec:
    """One-body player for ``TrajectoryGame.from_players`` (body index = player index)."""

    name: str
    dynamics: Dynamics
    costs: tuple[CostTerm, ...] = ()
    constraints: tuple[ConstraintTerm, ...] = ()


@dataclass(frozen=True)
class TrajectoryGame:
    horizon: int
    bodies: tuple[Body, ...]
    players: tuple[Player, ...]
    parameters: ParameterLayout
    shared_constraints: tuple[ConstraintTerm, ...] = ()
    shared_controls: tuple[SharedControls, ...] = ()
    structure: GameStructure = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "bodies", tuple(self.bodies))
        object.__setattr__(self, "players", tuple(self.players))
        object.__setattr__(self, "structure", GameStructure(self))

    @staticmethod
    def from_players(
        horizon: int,
        players: Sequence[PlayerSpec],
        parameters: ParameterLayout,
        shared_constraints: Sequence[ConstraintTerm] = (),
    ) -> TrajectoryGame:
        bodies = tuple(Body(p.name, p.dynamics, tuple(p.constraints)) for p in players)
        pl = tuple(Player(p.name, (i,), tuple(p.costs)) for i, p in enumerate(players))
        return TrajectoryGame(horizon, bodies, pl, parameters, tuple(shared_constraints))

    def with_horizon(self, horizon: int) -> TrajectoryGame:
        """The same game with horizon ``horizon`` (stage costs and constraints are
        time-invariant, so it is the same game, longer or shorter); made once per horizon and
        kept on this game."""
        if horizon == self.horizon:
            return self
        variants = self.__dict__.setdefault("_horizon_variants", {})
        if horizon not in variants:
            variants[horizon] = TrajectoryGame(horizon, self.bodies, self.players, self.parameters,
                                               self.shared_constraints, self.shared_controls)
        return variants[horizon]

    # -- convenience views -------------------------------------------------------------
    @property
    def dynamics(self) -> ProductDynamics:
        return ProductDynamics(tuple(b.dynamics for b in self.bodies))

    @property
    def state_dim(self) -> int:
        return self.structure.state_dim

    @property
    def control_dim(self) -> int:
        return self.structure.control_dim

    @property
    def param_dim(self) -> int:
        return self.parameters.dim

    def player_index(self, name: str) -> int:
        for i, p in enumerate(self.players):
            if p.name == name:
                return i
        raise KeyError(f"no player {name!r}; players are {[p.name for p in self.players]}")


def bound_constraints(dynamics: Dynamics, body: int) -> tuple[ConstraintTerm, ...]:
    """Box constraints from the dynamics' finite state and control bounds."""
    out = []
    for kind, lo, hi in (("x", dynamics.state_lower, dynamics.state_upper), ("u", dynamics.control_lower, dynamics.control_upper)):
        for i, (a, b) in enumerate(zip(lo, hi)):
            t = box(Var(body, kind, i), a, b)
            if t is not None:
                out.append(t)
    return tuple(out)


@dataclass
class ConstraintEntry:
    term: ConstraintTerm
    owners: tuple[int, ...]
    offset: int  # position in the per-stage constraint vector
    inputs: list[int]  # global stage-vector indices


@dataclass
class TermPlacement:
    term: object
    inputs: list[int]  # global stage-vector indices the term reads
    positions: list[int]  # positions of the term's inputs in the player's support


@dataclass
class Block:
    """Newton-matrix block of player ``player``: rows of own body ``row_body``, cols ``col_body``."""

    row_body: int
    col_body: int
    rows_pos: list[int]  # positions in the player's support
    cols_pos: list[int]
    rows_local: list[int]  # local stage-variable indices of the bodies
    cols_local: list[int]


@dataclass
class PlayerStructure:
    support: list[int]  # global stage-vector indices the player's terms touch, sorted
    costs: list[TermPlacement]
    constraints: list[tuple[int, list[int]]]  # owned nonlinear constraints: (entry index, positions)
    blocks: list[Block]
    own_bodies: tuple[int, ...]
    # per own body: (support positions, local indices) of the touched variables
    own_touched: dict[int, tuple[list[int], list[int]]]
    # owned linear constraints over the support, all at once: c_lin = y A^T + b, so the
    # Lagrangian gradient gets -lam @ lin_A and the barrier Hessian D @ lin_AA (flattened)
    lin_A: torch.Tensor = None  # (nc_stage, d)
    lin_AA: torch.Tensor = None  # (nc_stage, d * d)


class GameStructure:
    """Static index maps compiled once from a ``TrajectoryGame`` (validates it on the way)."""

    def __init__(self, game: TrajectoryGame):
        T = game.horizon
        if not isinstance(T, int) or T < 1:
            raise ValueError(f"horizon must be a positive int, got {T!r}")
        nb = len(game.bodies)
        if nb == 0 or not game.players:
            raise ValueError("a game needs at least one body and one player")
        self.T = T
        self.p = game.parameters.dim
        self.n = [b.dynamics.state_dim for b in game.bodies]
        self.m = [b.dynamics.control_dim for b in game.bodies]
        self.k = [n + m for n, m in zip(self.n, self.m)]
        self.zoff = _offsets(self.k)
        self.xoff = _offsets(self.n)
        self.uoff = _offsets(self.m)
        self.D = self.zoff[-1]
        self.state_dim = self.xoff[-1]
        self.control_dim = self.uoff[-1]
        self.dynamics = [b.dynamics for b in game.bodies]

        # ownership ---------------------------------------------------------------------
        owner = [-1] * nb
        for pi, pl in enumerate(game.players):
            for b in pl.bodies:
                if not 0 <= b < nb:
                    raise ValueError(f"player {pl.name!r} owns body {b}, but the game has {nb} bodies")
                if owner[b] != -1:
                    raise ValueError(f"body {b} is owned by two players")
                owner[b] = pi
        if -1 in owner:
            raise ValueError(f"bodies {[b for b in range(nb) if owner[b] == -1]} are owned by no player")
        self.owner = owner

        # unknowns: free controls, with shared prefixes --------------------------------
        shared = {s.body: s for s in game.shared_controls}
        if len(shared) != len(game.shared_controls):
            raise ValueError("a body can share controls with one source only")
        ctrl: list[list[int] | None] = [None] * nb
        M = 0
        order = [b for b in range(nb) if b not in shared] + [b for b in range(nb) if b in shared]
        for b in order:
            if b in shared:
                s = shared[b]
                if s.source in shared or not 0 <= s.source < nb:
                    raise ValueError(f"shared controls of body {b}: source {s.source} must be a body with free controls")
                if owner[s.source] != owner[b] or self.m[s.source] != self.m[b]:
                    raise ValueError(f"body {b} can only share controls with a body of the same player and control size")
                if not 1 <= s.steps <= T:
                    raise ValueError(f"shared steps must be in [1, {T}], got {s.steps}")
                src = ctrl[s.source]
                assert src is not None
                idx = list(src[: s.steps * self.m[b]])
                idx += list(range(M, M + (T - s.steps) * self.m[b]))
                M += (T - s.steps) * self.m[b]
            else:
                idx = list(range(M, M + T * self.m[b]))
                M += T * self.m[b]
            ctrl[b] = idx
        self.ctrl_index = [torch.tensor(c, dtype=torch.long) for c in ctrl]  # type: ignore[arg-type]
        # (start, stop) where a body's unknowns are one contiguous range, else None
        self.ctrl_range = [(c[0], c[-1] + 1) if c == list(range(c[0], c[-1] + 1)) else None for c in ctrl]  # type: ignore[index]
        self.M = M
        self.unknown_owner = torch.empty(M, dtype=torch.long)
        for b in range(nb):
            self.unknown_owner[self.ctrl_index[b]] = owner[b]

        # constraints ---------------------------------------------------------------------
        entries: list[ConstraintEntry] = []
        off = 0
        for bi, body in enumerate(game.bodies):
            for term in bound_constraints(body.dynamics, bi) + tuple(body.constraints):
                if set(term.bodies()) != {bi}:
                    raise ValueError(f"private constraint of body {bi} reads bodies {term.bodies()}; use shared_constraints")
                entries.append(ConstraintEntry(term, (owner[bi],), off, self._globals(term)))
                off += term.size
        for term in game.shared_constraints:
            owners = tuple(sorted({owner[b] for b in term.bodies()}))
            entries.append(ConstraintEntry(term, owners, off, self._globals(term)))
            off += term.size
        self.constraints = entries
        self.nc_stage = off
        self.NC = off * T
        # linear constraints of the whole stage vector as one matrix (zero rows for the others)
        self.linear_A = torch.zeros(off, self.D, dtype=torch.float64)
        self.linear_b = torch.zeros(off, dtype=torch.float64)
        self.nonlinear = []
        for ei, e in enumerate(entries):
            if isinstance(e.term, Linear):
                rows = slice(e.offset, e.offset + e.term.size)
                self.linear_A[rows][:, e.inputs] = torch.tensor(e.term.A, dtype=torch.float64)
                self.linear_b[rows] = torch.tensor(e.term.b, dtype=torch.float64)
            else:
                self.nonlinear.append(ei)

        # parameters ---------------------------------------------------------------------
        for pl in game.players:
            for term in pl.costs:
                self._globals(term)
                bad = [i for i in term.param_indices() if not 0 <= i < self.p]
                if bad:
                    raise ValueError(f"cost term {type(term).__name__} of {pl.name!r} reads theta entries {bad}, but theta has {self.p}")

        # players ----------------------------------------------------------------------------
        self.players: list[PlayerStructure] = []
        for pi, pl in enumerate(game.players):
            self.players.append(self._player(pi, pl))

        # batching of bodies with interchangeable dynamics
        groups: dict[tuple, list[int]] = {}
        for b, d in enumerate(self.dynamics):
            groups.setdefault(d._key(), []).append(b)
        self.groups = list(groups.values())
        self._device_cache: dict = {}

    def _globals(self, term) -> list[int]:
        out = []
        for v in term.inputs():
            if not 0 <= v.body < len(self.n):
                raise ValueError(f"{type(term).__name__} reads body {v.body}, but the game has {len(self.n)} bodies")
            lim = self.n[v.body] if v.kind == "x" else self.m[v.body]
            if v.index >= lim:
                raise ValueError(f"{type(term).__name__} reads {v.kind}[{v.index}] of body {v.body}, which has {lim} entries")
            out.append(self.zoff[v.body] + v.index + (self.n[v.body] if v.kind == "u" else 0))
        return out

    def body_of(self, g: int) -> int:
        for b in range(len(self.k)):
            if self.zoff[b] <= g < self.zoff[b + 1]:
                return b
        raise IndexError(g)

    def _player(self, pi: int, pl: Player) -> PlayerStructure:
        cost_inputs = [self._globals(t) for t in pl.costs]
        owned = [(ei, e) for ei, e in enumerate(self.constraints) if pi in e.owners]
        touched = set(g for inp in cost_inputs for g in inp) | set(g for _, e in owned for g in e.inputs)
        own_bodies = tuple(pl.bodies)
        support = sorted(touched)
        pos = {g: i for i, g in enumerate(support)}
        costs = [TermPlacement(t, inp, [pos[g] for g in inp]) for t, inp in zip(pl.costs, cost_inputs)]
        cons = [(ei, [pos[g] for g in e.inputs]) for ei, e in owned if ei in self.nonlinear]
        lin_A = torch.zeros(self.nc_stage, len(support), dtype=torch.float64)
        for ei, e in owned:
            if ei not in self.nonlinear:
                rows = slice(e.offset, e.offset + e.term.size)
                lin_A[rows] = self.linear_A[rows][:, support]
        lin_AA = (lin_A[:, :, None] * lin_A[:, None, :]).reshape(self.nc_stage, len(support) ** 2)
        # couplings: for each term, which (own body, other body) variable pairs it links
        pair_rows: dict[tuple[int, int], set[int]] = {}
        pair_cols: dict[tuple[int, int], set[int]] = {}
        for inp in cost_inputs + [e.inputs for _, e in owned]:
            for b in own_bodies:
                mine = [g for g in inp if self.body_of(g) == b]
                if not mine:
                    continue
                for b2 in {self.body_of(g) for g in inp}:
                    theirs = [g for g in inp if self.body_of(g) == b2]
                    pair_rows.setdefault((b, b2), set()).update(mine)
                    pair_cols.setdefault((b, b2), set()).update(theirs)
        blocks = []
        for b in own_bodies:
            if (b, b) not in pair_rows:  # no term touches the body: block from dynamics curvature only
                pair_rows[(b, b)], pair_cols[(b, b)] = set(), set()
        for (b, b2), rows in sorted(pair_rows.items()):
            if b == b2:  # within a body the block is the full touched set, so rows = cols
                rows = cols = sorted(g for g in support if self.body_of(g) == b)
            else:
                rows, cols = sorted(rows), sorted(pair_cols[(b, b2)])
            blocks.append(Block(b, b2, [pos[g] for g in rows], [pos[g] for g in cols],
                                [g - self.zoff[b] for g in rows], [g - self.zoff[b2] for g in cols]))
        own_touched = {}
        for b in own_bodies:
            gs = [g for g in support if self.body_of(g) == b]
            own_touched[b] = ([pos[g] for g in gs], [g - self.zoff[b] for g in gs])
        return PlayerStructure(support, costs, cons, blocks, own_bodies, own_touched, lin_A, lin_AA)

    def const(self, name, tensor: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """Copy of a constant matrix of the structure on ``like``'s device and dtype (cached)."""
        key = ("const", name, str(like.device), like.dtype)
        if key not in self._device_cache:
            self._device_cache[key] = tensor.to(device=like.device, dtype=like.dtype)
        return self._device_cache[key]

    def index(self, name, device) -> torch.Tensor:
        """Device copy of a named index tensor (cached)."""
        key = (name, str(device))
        if key not in self._device_cache:
            self._device_cache[key] = self._build_index(name).to(device)
        return self._device_cache[key]

    def _build_index(self, name) -> torch.Tensor:
        kind, *rest = name
        if kind == "ctrl":
            return self.ctrl_index[rest[0]]
        if kind == "kflat":
            b, b2 = rest
            return (self.ctrl_index[b][:, None] * self.M + self.ctrl_index[b2][None, :]).flatten()
        raise KeyError(name)


def _offsets(sizes: Sequence[int]) -> list[int]:
    out = [0]
    for s in sizes:
        out.append(out[-1] + s)
    return out
