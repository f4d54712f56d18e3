"""Game terms and dynamics models from plain torch functions, and a derivative checker.

The library's terms and models write their derivatives out by hand (the fast path). A
researcher trying a new cost, constraint or vehicle model can instead give one plain
per-sample torch function and get the derivatives the solver needs from ``torch.func``
(``vmap`` over the batch of ``grad`` / ``jacfwd`` / ``hessian``): slower, but correct, and usable
anywhere a hand-written term is (the solver, its implicit gradients, the multi-hypothesis
game's re-targeting with ``Remap``).

- ``AutoCost(weight, fn=, vars=, params=, scale=)``: ``fn(y, p) -> ()``, the stage cost of the inputs
  ``y: (k,)`` (the variables ``vars`` of the stage vector) and the parameter entries
  ``p = theta[params]: (q,)``; ``weight`` and ``scale`` as for every ``CostTerm``.
- ``AutoConstraint(fn=, vars=, dim=, params=)``: ``fn(y, p) -> (dim,)``, constraint values
  ``>= 0``; treated as nonlinear.
- ``AutoDynamics(fn, state_dim, control_dim)``: ``fn(x, u) -> x_next`` for one state ``(n,)``
  and control ``(m,)``, with the usual bounds and names.

``automatic(term)``, ``automatic_dynamics(model)`` and ``automatic_game(game)`` make automatic
copies of hand-written pieces (their value functions, differentiated): the same game, solved
both ways, checks a hand-written game end to end.

``check_derivatives(obj, ...)`` compares the derivatives a term or model provides (hand-written
or automatic) with ``torch.func`` derivatives of its value function at given or random
inputs, and returns the largest errors (``DerivativeCheck``); use it on every new hand-written
term. The functions must be written with torch operations that ``torch.func.vmap`` supports
(no in-place writes into tensors created inside them, no ``.item()``, no data-dependent Python
control flow).

Cost of the automatic path (2-player intersection, bicycle dynamics and collision cost made
automatic): see ``docs/benchmarks.md``.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch.func import grad, grad_and_value, hessian, jacfwd, vmap

from .constraints import ConstraintTerm, Linear
from .costs import CostTerm
from .dynamics import Dynamics
from .game import Body, Player, TrajectoryGame
from .terms import Tensor, Var, theta_field, vars_field


def _params(theta: Tensor, idx: tuple[int, ...], lead: torch.Size) -> Tensor:
    """``theta[:, idx]`` broadcast to the leading dimensions ``lead = (B, T, ...)``: ``(*lead, q)``."""
    p = theta[:, list(idx)] if idx else theta[:, :0]
    return p.view(p.shape[0], *([1] * (len(lead) - 1)), p.shape[-1]).expand(*lead, p.shape[-1])


def _flat_vmap(f: Callable, *args: Tensor) -> Tensor | tuple[Tensor, ...]:
    """``vmap(f)`` over every leading dimension that the arguments' last dimensions leave."""
    lead = args[0].shape[:-1]
    n = lead.numel()
    flat = [a.reshape(n, a.shape[-1]) for a in args]
    out = vmap(f)(*flat)
    if isinstance(out, tuple):
        return tuple(o.reshape(*lead, *o.shape[1:]) for o in out)
    return out.reshape(*lead, *out.shape[1:])


def _check_fn(fn) -> None:
    if not callable(fn):
        raise ValueError(f"an automatic term needs a callable fn(y, p), got {fn!r}")


@dataclass(frozen=True)
class AutoCost(CostTerm):
    """``w * s(theta) * fn(y, theta[params])`` with derivatives by ``torch.func``."""

    fn: Callable[[Tensor, Tensor], Tensor] | None = None
    vars: tuple[Var, ...] = vars_field(default=())
    params: tuple[int, ...] = theta_field(default=())

    def __post_init__(self):
        _check_fn(self.fn)
        if not self.vars:
            raise ValueError("AutoCost needs at least one input variable (vars)")

    def inputs(self):
        return self.vars

    def _raw(self, y, theta):
        p = _params(theta, self.params, y.shape[:-1])
        g, v, H = _flat_vmap(lambda a, b: (*grad_and_value(self.fn)(a, b), hessian(self.fn)(a, b)), y, p)
        return v, g, H


@dataclass(frozen=True)
class AutoConstraint(ConstraintTerm):
    """``fn(y, theta[params]) >= 0`` (``size`` values) with derivatives by ``torch.func``."""

    fn: Callable[[Tensor, Tensor], Tensor] | None = None
    vars: tuple[Var, ...] = vars_field(default=())
    dim: int = 1
    params: tuple[int, ...] = theta_field(default=())
    linear = False

    def __post_init__(self):
        _check_fn(self.fn)
        if not self.vars or self.dim < 1:
            raise ValueError(f"AutoConstraint needs input variables and dim >= 1, got {len(self.vars)} and {self.dim}")

    @property
    def size(self) -> int:
        return self.dim

    def inputs(self):
        return self.vars

    def _values(self, y, p):
        c = self.fn(y, p)
        return c.reshape(self.dim)

    def evaluate(self, y, theta):
        p = _params(theta, self.params, y.shape[:-1])
        return _flat_vmap(lambda a, b: (self._values(a, b), jacfwd(self._values)(a, b)), y, p)

    def contract_hessian(self, y, theta, lam):
        p = _params(theta, self.params, y.shape[:-1])
        return _flat_vmap(lambda a, b, l: hessian(lambda z: (l * self._values(z, b)).sum())(a), y, p, lam)


class AutoDynamics(Dynamics):
    """``x' = fn(x, u)`` for one state ``(n,)`` and control ``(m,)``, derivatives by ``torch.func``."""

    def __init__(self, fn: Callable[[Tensor, Tensor], Tensor], state_dim: int, control_dim: int,
                 state_lower=None, state_upper=None, control_lower=None, control_upper=None,
                 state_names: tuple[str, ...] = (), control_names: tuple[str, ...] = ()):
        _check_fn(fn)
        if state_dim < 1 or control_dim < 1:
            raise ValueError(f"AutoDynamics needs state_dim, control_dim >= 1, got {state_dim}, {control_dim}")
        for names, dim, what in ((state_names, state_dim, "state_names"), (control_names, control_dim, "control_names")):
            if names and len(names) != dim:
                raise ValueError(f"{what} has {len(names)} entries but the dimension is {dim}")
        self.fn = fn
        self.state_dim, self.control_dim = int(state_dim), int(control_dim)
        self.state_names, self.control_names = tuple(state_names), tuple(control_names)
        self.hessian_support = tuple(range(self.state_dim + self.control_dim))
        self._init_bounds(state_lower, state_upper, control_lower, control_upper)

    def _key(self) -> tuple:
        return super()._key() + (self.fn,)

    def _w(self, w: Tensor) -> Tensor:
        return self.fn(w[: self.state_dim], w[self.state_dim :]).reshape(self.state_dim)

    def step(self, x, u):
        return _flat_vmap(lambda a, b: self.fn(a, b).reshape(self.state_dim), x, u)

    def jacobians(self, x, u):
        J = _flat_vmap(jacfwd(self._w), torch.cat((x, u), -1))
        return J[..., : self.state_dim], J[..., self.state_dim :]

    def contract_hessian(self, x, u, p):
        return _flat_vmap(lambda w, q: hessian(lambda v: (q * self._w(v)).sum())(w), torch.cat((x, u), -1), p)


# ---------------------------------------------------------------------------------------------
# automatic copies of hand-written terms and games


def automatic(term, theta_dim: int):
    """An automatic copy of a hand-written cost or constraint term: its value function,
    differentiated by ``torch.func`` (a ``Linear`` constraint is returned as it is: the
    solver treats linear constraints as one matrix, without derivatives of their own)."""
    if isinstance(term, Linear):
        return term
    is_cost = isinstance(term, CostTerm)
    if not is_cost and not isinstance(term, ConstraintTerm):
        raise ValueError(f"automatic takes a CostTerm or ConstraintTerm, got {type(term).__name__}")
    idx = tuple(i for i in term.param_indices() if not (is_cost and i == term.scale))
    where = torch.tensor(idx, dtype=torch.long)

    def full_theta(p):  # the entries the term reads, at their places in theta
        out = p.new_zeros(theta_dim)
        return out.index_copy(0, where.to(p.device), p) if idx else out

    if is_cost:
        def fn(y, p):
            return term._raw(y[None, None], full_theta(p)[None])[0].reshape(())

        return AutoCost(term.weight, fn=fn, vars=term.inputs(), params=idx, scale=term.scale)

    def cfn(y, p):
        return term.evaluate(y[None, None], full_theta(p)[None])[0].reshape(term.size)

    return AutoConstraint(fn=cfn, vars=term.inputs(), dim=term.size, params=idx)


def automatic_dynamics(model: Dynamics) -> AutoDynamics:
    """An ``AutoDynamics`` copy of a model: its ``step``, differentiated by ``torch.func``."""
    return AutoDynamics(lambda x, u: model.step(x[None], u[None])[0], model.state_dim, model.control_dim,
                        model.state_lower, model.state_upper, model.control_lower, model.control_upper,
                        model.state_names, model.control_names)


def automatic_game(game: TrajectoryGame) -> TrajectoryGame:
    """The same game with every dynamics model and nonlinear term differentiated by
    ``torch.func``: it has the same equilibria; solving both checks a hand-written game end to end."""
    p = game.param_dim
    bodies = tuple(Body(b.name, automatic_dynamics(b.dynamics), tuple(automatic(c, p) for c in b.constraints))
                   for b in game.bodies)
    players = tuple(Player(pl.name, pl.bodies, tuple(automatic(c, p) for c in pl.costs)) for pl in game.players)
    return TrajectoryGame(game.horizon, bodies, players, game.parameters,
                          tuple(automatic(c, p) for c in game.shared_constraints), game.shared_controls)


# ---------------------------------------------------------------------------------------------
# the checker


@dataclass
class DerivativeCheck:
    """Largest absolute differences between provided and ``torch.func`` derivatives.

    ``errors``: name -> ``max |provided - autodiff|``; ``scales``: name -> ``max |autodiff|`` (so a
    relative error is ``errors[k] / scales[k]``); ``ok``: every error within
    ``atol + rtol * scale``."""

    errors: dict[str, float] = field(default_factory=dict)
    scales: dict[str, float] = field(default_factory=dict)
    ok: bool = True

    def add(self, name: str, provided: Tensor, reference: Tensor, atol: float, rtol: float) -> None:
        if provided.shape != reference.shape:
            raise ValueError(f"{name}: the provided derivative has shape {tuple(provided.shape)}, "
                             f"autodiff gives {tuple(reference.shape)}")
        err = float((provided - reference).abs().max()) if provided.numel() else 0.0
        scale = float(reference.abs().max()) if reference.numel() else 0.0
        self.errors[name], self.scales[name] = err, scale
        self.ok = self.ok and err <= atol + rtol * scale


def _random_inputs(obj, batch: int, theta_dim: int | None, generator: torch.Generator):
    kw = {"dtype": torch.float64, "generator": generator}
    if isinstance(obj, Dynamics):
        return torch.randn(batch, obj.state_dim, **kw), torch.randn(batch, obj.control_dim, **kw)
    k = len(obj.inputs())
    p = theta_dim if theta_dim is not None else (max(obj.param_indices(), default=-1) + 1)
    return torch.randn(batch, 1, k, **kw), torch.rand(batch, p, **kw) + 0.5


def check_derivatives(obj, inputs: tuple[Tensor, Tensor] | None = None, *, batch: int = 16, theta_dim: int | None = None,
                      atol: float = 1e-8, rtol: float = 1e-6, seed: int = 0) -> DerivativeCheck:
    """Compare the derivatives of a cost term, constraint term or dynamics model with autodiff.

    ``inputs``: ``(y (B, T, k), theta (B, p))`` for terms, ``(x (..., n), u (..., m))`` for
    dynamics; default: ``batch`` random draws (standard normal inputs, ``theta`` uniform in
    ``[0.5, 1.5]``, ``theta_dim`` entries or as many as the term reads). Pick inputs away from
    the term's kinks (a hinge's switching point). Checked: cost gradient and Hessian;
    constraint Jacobian and multiplier-contracted Hessian (random multipliers); dynamics
    Jacobians and costate-contracted Hessian (random costates) on ``hessian_support``.
    """
    if not isinstance(obj, (CostTerm, ConstraintTerm, Dynamics)):
        raise ValueError(f"check_derivatives takes a CostTerm, ConstraintTerm or Dynamics, got {type(obj).__name__}")
    g = torch.Generator().manual_seed(seed)
    a, b = inputs if inputs is not None else _random_inputs(obj, batch, theta_dim, g)
    a, b = torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)
    out = DerivativeCheck()
    if isinstance(obj, Dynamics):
        x, u = a, b
        n = obj.state_dim
        f = lambda w: obj.step(w[:n][None], w[n:][None])[0]  # noqa: E731
        w = torch.cat((x, u), -1)
        J = _flat_vmap(jacfwd(f), w)
        A, Bm = obj.jacobians(x, u)
        out.add("df/dx", A, J[..., :n], atol, rtol)
        out.add("df/du", Bm, J[..., n:], atol, rtol)
        p = torch.randn(x.shape, dtype=torch.float64, generator=g)
        H = _flat_vmap(lambda v, q: hessian(lambda z: (q * f(z)).sum())(v), w, p)
        sup = list(obj.hessian_support)
        out.add("sum_k p_k d2f_k", obj.contract_hessian(x, u, p), H[..., sup, :][..., :, sup], atol, rtol)
        return out
    y, theta = a, b
    if y.ndim != 3 or theta.ndim != 2 or theta.shape[0] != y.shape[0]:
        raise ValueError(f"term inputs must be y (B, T, k) and theta (B, p), got {tuple(y.shape)} and {tuple(theta.shape)}")
    B, T, k = y.shape
    th = theta[:, None, :].expand(B, T, theta.shape[-1])
    if isinstance(obj, CostTerm):
        f = lambda v, t: obj.derivatives(v[None, None], t[None])[0].reshape(())  # noqa: E731
        _, gy, Hy = obj.derivatives(y, theta)
        out.add("gradient", gy, _flat_vmap(grad(f), y, th), atol, rtol)
        out.add("hessian", Hy, _flat_vmap(hessian(f), y, th), atol, rtol)
        return out
    # a ConstraintTerm
    f = lambda v, t: obj.evaluate(v[None, None], t[None])[0].reshape(obj.size)  # noqa: E731
    _, J = obj.evaluate(y, theta)
    out.add("jacobian", J, _flat_vmap(jacfwd(f), y, th), atol, rtol)
    lam = torch.rand(B, T, obj.size, dtype=torch.float64, generator=g)
    provided = obj.contract_hessian(y, theta, lam)
    ref = _flat_vmap(lambda v, t, l: hessian(lambda z: (l * f(z, t)).sum())(v), y, th, lam)
    out.add("sum_j lam_j d2c_j", torch.zeros_like(ref) if provided is None else provided, ref, atol, rtol)
    return out
