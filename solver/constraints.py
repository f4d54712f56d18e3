"""Library of stage inequality constraints ``c(y_t; theta) >= 0`` with closed-form derivatives.

Each term maps its inputs ``y: (B, T, k)`` to ``nc`` constraint values and returns
``(c (B, T, nc), jac (B, T, nc, k))``; nonlinear terms also contract their Hessians with
multipliers: ``contract_hessian(y, theta, lam (B, T, nc)) -> (B, T, k, k)``.

Terms:

- ``Linear``: ``c = A y + b`` (state and control boxes, lane half-planes);
  ``box`` builds the two-sided bound of one variable.
- ``SmoothMax``: ``c = (1/kappa) log sum_j exp(kappa (a_j . y + b_j))``, a smooth
  over-approximation of ``max_j (a_j . y + b_j)``: ``c >= 0`` describes (slightly more than)
  the union of the half-planes. The intersection's human, who may turn left or go straight,
  is confined this way.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .terms import StageTerm, Tensor, Var, vars_field


@dataclass(frozen=True)
class ConstraintTerm(StageTerm):
    linear = True

    @property
    def size(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def evaluate(self, y: Tensor, theta: Tensor) -> tuple[Tensor, Tensor]:  # pragma: no cover
        raise NotImplementedError

    def contract_hessian(self, y: Tensor, theta: Tensor, lam: Tensor) -> Tensor | None:
        return None


@dataclass(frozen=True)
class Linear(ConstraintTerm):
    """``A y + b >= 0`` with constant ``A: (nc, k)`` and ``b: (nc,)`` given as nested tuples."""

    vars: tuple[Var, ...] = vars_field(default=())
    A: tuple[tuple[float, ...], ...] = ()
    b: tuple[float, ...] = ()

    def __post_init__(self):
        k = len(self.vars)
        if not self.A or any(len(r) != k for r in self.A) or len(self.b) != len(self.A):
            raise ValueError(
                f"Linear constraint needs A of shape (nc, {k}) and b of shape (nc,), got {len(self.A)} rows "
                f"of lengths {[len(r) for r in self.A]} and {len(self.b)} offsets"
            )

    @property
    def size(self) -> int:
        return len(self.b)

    def inputs(self):
        return self.vars

    def evaluate(self, y, theta):
        A = torch.tensor(self.A, dtype=y.dtype, device=y.device)
        b = torch.tensor(self.b, dtype=y.dtype, device=y.device)
        return y @ A.T + b, A.expand(y.shape[:-1] + A.shape)


def box(var: Var, lower: float = -math.inf, upper: float = math.inf) -> Linear | None:
    """``lower <= var <= upper`` as a ``Linear`` term (finite sides only); ``None`` if unbounded."""
    if lower > upper:
        raise ValueError(f"box lower bound {lower} exceeds upper bound {upper} for {var}")
    rows, offs = [], []
    if math.isfinite(lower):
        rows.append((1.0,))
        offs.append(-lower)
    if math.isfinite(upper):
        rows.append((-1.0,))
        offs.append(upper)
    if not rows:
        return None
    return Linear(vars=(var,), A=tuple(rows), b=tuple(offs))


def half_plane(vars: tuple[Var, ...], normal: tuple[float, ...], offset: float) -> Linear:
    """``normal . y + offset >= 0``."""
    return Linear(vars=vars, A=(tuple(float(a) for a in normal),), b=(float(offset),))


@dataclass(frozen=True)
class SmoothMax(ConstraintTerm):
    """``(1/kappa) log sum_j exp(kappa (A_j . y + b_j)) >= 0`` (one constraint)."""

    vars: tuple[Var, ...] = vars_field(default=())
    A: tuple[tuple[float, ...], ...] = ()
    b: tuple[float, ...] = ()
    sharpness: float = 5.0
    linear = False

    def __post_init__(self):
        k = len(self.vars)
        if len(self.A) < 2 or any(len(r) != k for r in self.A) or len(self.b) != len(self.A):
            raise ValueError(f"SmoothMax needs >= 2 rows of length {k} in A and matching b")
        if self.sharpness <= 0:
            raise ValueError(f"SmoothMax sharpness must be positive, got {self.sharpness}")

    @property
    def size(self) -> int:
        return 1

    def inputs(self):
        return self.vars

    def _parts(self, y):
        A = torch.tensor(self.A, dtype=y.dtype, device=y.device)
        b = torch.tensor(self.b, dtype=y.dtype, device=y.device)
        lin = y @ A.T + b  # (B, T, J)
        k = self.sharpness
        c = torch.logsumexp(k * lin, -1) / k
        pi = torch.softmax(k * lin, -1)
        return A, c, pi

    def evaluate(self, y, theta):
        A, c, pi = self._parts(y)
        return c[..., None], (pi @ A)[..., None, :]

    def contract_hessian(self, y, theta, lam):
        A, _, pi = self._parts(y)
        abar = pi @ A  # (B, T, k)
        second = torch.einsum("btj,jk,jl->btkl", pi, A, A)
        H = self.sharpness * (second - abar[..., :, None] * abar[..., None, :])
        return lam[..., 0, None, None] * H
