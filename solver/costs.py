"""Library of stage-cost terms with closed-form derivatives.

A player's cost is ``J = sum_{t=0}^{T-1} sum_terms w * s(theta) * l(y_t; theta)`` where ``y_t``
are the term's inputs at stage ``t`` (see ``terms.py``), ``w`` the term's constant weight and
``s(theta)`` an optional entry of ``theta`` scaling the term (the multi-hypothesis game puts the
belief weights there). Each term returns ``(value (B, T), grad (B, T, k), hess (B, T, k, k))``.

Terms:

- ``Tracking``: ``w ||y - theta[target]||^2`` (goal positions, reference speeds);
  ``goal_tracking`` and ``speed_tracking`` build the usual cases.
- ``ControlEffort``: ``w ||u||^2``.
- ``RelativeTracking``: ``w ||y_a - y_b - theta[offset]||^2`` (formations, following at a gap).
- ``CollisionHinge``: ``w max(0, d - ||p_a - p_b||_eps)^3`` with the smoothed distance
  ``||x||_eps = sqrt(x'x + eps)``; twice continuously differentiable.
- ``GapHinge``: ``w max(0, d - (y_front - y_rear))^3``, a one-sided headway cost for vehicles
  in one lane (it keeps penalizing if the rear vehicle gets ahead).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .terms import StageTerm, Tensor, Var, gather_theta, theta_field, us, vars_field, xs


@dataclass(frozen=True)
class CostTerm(StageTerm):
    weight: float = 1.0
    scale: int | None = theta_field(default=None, kw_only=True)

    def derivatives(self, y: Tensor, theta: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        v, g, H = self._raw(y, theta)
        w = self.weight
        if self.scale is not None:
            s = theta[:, self.scale].view(-1, 1)
            return w * s * v, (w * s)[..., None] * g, (w * s)[..., None, None] * H
        return w * v, w * g, w * H

    def value(self, y: Tensor, theta: Tensor) -> Tensor:
        return self.derivatives(y, theta)[0]

    def _raw(self, y: Tensor, theta: Tensor):  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass(frozen=True)
class Tracking(CostTerm):
    """``w ||y - theta[target]||^2`` for inputs ``vars`` and parameter entries ``target``."""

    vars: tuple[Var, ...] = vars_field(default=())
    target: tuple[int, ...] = theta_field(default=())

    def __post_init__(self):
        if len(self.vars) != len(self.target) or not self.vars:
            raise ValueError(f"Tracking needs as many targets as variables, got {len(self.vars)} and {len(self.target)}")

    def inputs(self):
        return self.vars

    def _raw(self, y, theta):
        e = y - gather_theta(theta, self.target)
        k = y.shape[-1]
        H = 2.0 * torch.eye(k, dtype=y.dtype, device=y.device).expand(y.shape[:-1] + (k, k))
        return (e * e).sum(-1), 2.0 * e, H


def goal_tracking(body: int, goal: tuple[int, int], position=(0, 1), weight: float = 1.0, scale=None) -> Tracking:
    """Squared distance of the body's position (state entries ``position``) to ``theta[goal]``."""
    return Tracking(weight, vars=xs(body, *position), target=tuple(goal), scale=scale)


def speed_tracking(body: int, reference: int, velocity: int, weight: float = 1.0, scale=None) -> Tracking:
    """Squared deviation of state entry ``velocity`` from the reference speed ``theta[reference]``."""
    return Tracking(weight, vars=xs(body, velocity), target=(reference,), scale=scale)


@dataclass(frozen=True)
class ControlEffort(CostTerm):
    """``w ||u||^2`` over the control entries ``vars``."""

    vars: tuple[Var, ...] = vars_field(default=())

    def __post_init__(self):
        if not self.vars or any(v.kind != "u" for v in self.vars):
            raise ValueError("ControlEffort reads control variables only")

    @staticmethod
    def of(body: int, control_dim: int, weight: float = 0.1, scale=None) -> ControlEffort:
        return ControlEffort(weight, vars=us(body, *range(control_dim)), scale=scale)

    def inputs(self):
        return self.vars

    def _raw(self, y, theta):
        k = y.shape[-1]
        H = 2.0 * torch.eye(k, dtype=y.dtype, device=y.device).expand(y.shape[:-1] + (k, k))
        return (y * y).sum(-1), 2.0 * y, H


@dataclass(frozen=True)
class RelativeTracking(CostTerm):
    """``w ||y_a - y_b - theta[offset]||^2`` for equally long variable tuples ``a`` and ``b``."""

    a: tuple[Var, ...] = vars_field(default=())
    b: tuple[Var, ...] = vars_field(default=())
    offset: tuple[int, ...] = theta_field(default=())

    def __post_init__(self):
        if not self.a or len(self.a) != len(self.b) or len(self.offset) != len(self.a):
            raise ValueError("RelativeTracking needs tuples a, b and offset of one common length")

    def inputs(self):
        return self.a + self.b

    def _raw(self, y, theta):
        k = len(self.a)
        e = y[..., :k] - y[..., k:] - gather_theta(theta, self.offset)
        eye = torch.eye(k, dtype=y.dtype, device=y.device)
        H = 2.0 * torch.cat((torch.cat((eye, -eye), 1), torch.cat((-eye, eye), 1)), 0)
        return (e * e).sum(-1), 2.0 * torch.cat((e, -e), -1), H.expand(y.shape[:-1] + H.shape)


@dataclass(frozen=True)
class CollisionHinge(CostTerm):
    """``w max(0, distance - ||p_a - p_b||_eps)^3`` with ``||x||_eps = sqrt(x'x + eps)``.

    ``a`` and ``b`` are equally long tuples of state variables (positions of two bodies, one
    or two coordinates each). The hinge is cubic, so value, gradient and Hessian are continuous.
    """

    a: tuple[Var, ...] = vars_field(default=())
    b: tuple[Var, ...] = vars_field(default=())
    distance: float = 0.0
    eps: float = 1e-4

    def __post_init__(self):
        if len(self.a) != len(self.b) or not self.a:
            raise ValueError(f"CollisionHinge needs position tuples of equal length, got {len(self.a)} and {len(self.b)}")
        if self.distance <= 0:
            raise ValueError(f"CollisionHinge distance must be positive, got {self.distance}")

    def inputs(self):
        return self.a + self.b

    def _raw(self, y, theta):
        k = len(self.a)
        delta = y[..., :k] - y[..., k:]
        d = torch.sqrt((delta * delta).sum(-1) + self.eps)
        h = torch.clamp(self.distance - d, min=0.0)
        n = delta / d[..., None]
        g_delta = -3.0 * (h * h)[..., None] * n
        eye = torch.eye(k, dtype=y.dtype, device=y.device)
        outer = n[..., :, None] * n[..., None, :]
        H_delta = 6.0 * h[..., None, None] * outer - 3.0 * (h * h / d)[..., None, None] * (eye - outer)
        g = torch.cat((g_delta, -g_delta), -1)
        H = torch.cat((torch.cat((H_delta, -H_delta), -1), torch.cat((-H_delta, H_delta), -1)), -2)
        return h**3, g, H


@dataclass(frozen=True)
class GapHinge(CostTerm):
    """``w max(0, distance - (front - rear))^3`` for two scalar state variables."""

    front: tuple[Var, ...] = vars_field(default=())
    rear: tuple[Var, ...] = vars_field(default=())
    distance: float = 0.0

    def __post_init__(self):
        if len(self.front) != 1 or len(self.rear) != 1:
            raise ValueError("GapHinge reads one front and one rear variable")

    def inputs(self):
        return self.front + self.rear

    def _raw(self, y, theta):
        h = torch.clamp(self.distance - (y[..., 0] - y[..., 1]), min=0.0)
        sign = y.new_tensor([-1.0, 1.0])  # dh/dy
        g = 3.0 * (h * h)[..., None] * sign
        H = 6.0 * h[..., None, None] * (sign[:, None] * sign[None, :])
        return h**3, g, H
