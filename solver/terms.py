"""Stage-term base: how a cost or constraint term names the variables it reads.

A game's stage ``t`` (``t = 0 .. T-1``) has the joint stage vector ``z_t`` made of, for every
body ``b``, the state after the step ``x^b_{t+1}`` and the control of the step ``u^b_t``.
A term reads a few entries of ``z_t`` (its *inputs* ``y_t``, gathered in declared order) and
a few entries of ``theta``, and returns its value with closed-form first and second
derivatives with respect to ``y``, batched over ``(B, T)``. The solver scatters these small
derivatives into each player's stage Hessian; it never differentiates a term generically.

Variables are written ``Var(body, "x", i)`` (state component ``i`` of ``x_{t+1}``) or
``Var(body, "u", j)`` (control component ``j`` of ``u_t``). Terms are frozen dataclasses and
can be re-targeted to other bodies and parameter entries with ``remap`` (used by the
multi-hypothesis game, which makes copies of the players of a base game).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch

Tensor = torch.Tensor


@dataclass(frozen=True)
class Var:
    body: int
    kind: str  # "x": component of the state after the step; "u": component of the control
    index: int

    def __post_init__(self):
        if self.kind not in ("x", "u"):
            raise ValueError(f"Var.kind must be 'x' or 'u', got {self.kind!r}")
        if self.index < 0 or self.body < 0:
            raise ValueError(f"Var body and index must be non-negative, got {self}")


def xs(body: int, *indices: int) -> tuple[Var, ...]:
    return tuple(Var(body, "x", i) for i in indices)


def us(body: int, *indices: int) -> tuple[Var, ...]:
    return tuple(Var(body, "u", i) for i in indices)


@dataclass(frozen=True)
class Remap:
    """Where copies of terms go: body ``b`` -> ``bodies[b]``, theta index ``i`` -> ``theta(i)``."""

    bodies: Mapping[int, int]
    theta: Callable[[int], int]

    def var(self, v: Var) -> Var:
        return Var(self.bodies[v.body], v.kind, v.index)


class StageTerm:
    """Common interface of cost and constraint terms (see the module docstring)."""

    def inputs(self) -> tuple[Var, ...]:  # pragma: no cover - abstract
        raise NotImplementedError

    def param_indices(self) -> tuple[int, ...]:
        """Entries of ``theta`` the term reads (fields declared with ``theta_field``)."""
        out: list[int] = []
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            if f.metadata.get("theta"):
                val = getattr(self, f.name)
                if val is not None:
                    out.extend((val,) if isinstance(val, int) else val)
        return tuple(out)

    def bodies(self) -> tuple[int, ...]:
        return tuple(sorted({v.body for v in self.inputs()}))

    def remap(self, r: Remap) -> StageTerm:
        """A copy reading the re-targeted bodies and parameter entries."""
        changes = {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            val = getattr(self, f.name)
            if f.metadata.get("vars"):
                changes[f.name] = tuple(r.var(v) for v in val)
            elif f.metadata.get("theta"):
                if val is None:
                    continue
                changes[f.name] = r.theta(val) if isinstance(val, int) else tuple(r.theta(i) for i in val)
        return dataclasses.replace(self, **changes)


def vars_field(**kw):
    return dataclasses.field(metadata={"vars": True}, **kw)


def theta_field(**kw):
    return dataclasses.field(metadata={"theta": True}, **kw)


def gather_theta(theta: Tensor, idx: tuple[int, ...]) -> Tensor:
    """``theta[:, idx]`` shaped ``(B, 1, len(idx))`` to broadcast over stages."""
    return theta[:, list(idx)].unsqueeze(1)
