"""Compiled per-pass kernels of the interior-point solver (``SolverOptions(compile=True)``).

``torch.compile`` (inductor) fuses the many small per-stage operations of the evaluation
(``assembly.evaluate``), of the Newton matrix (``newton.newton_matrix``) and of the
predictor-corrector direction from its factorization (``interior_point._newton_step``: the
constraint products, the two triangular solves, the step to the boundary) into a few
generated loops. That pays where a pass is bound by the overhead of launching operations,
i.e. small batches: on the 2-core CPU of ``BENCHMARKS.md`` (``benchmarks/compile_pass.py``,
T = 15, one thread) the evaluation runs 6.0x faster at B = 1 and 6.9x at B = 16, and still
1.3-1.7x at B = 256 (T = 20). The Newton matrix runs 4.1x faster at B = 1 but 0.63x at B = 16
and 0.73-0.79x at B = 256: beyond a few instances its batched products are BLAS calls that
inductor's loops do not beat, so it is compiled only for batches up to ``NEWTON_MAX_BATCH``.

The kernels are the same functions, compiled: results agree with the eager ones to rounding.
The first solve of a game structure compiles them (about half a minute per kernel on that
machine; inductor keeps the generated code on disk, so later processes take seconds), and the
first solve with another batch size recompiles once with dynamic shapes. Compiling needs
inductor's CPU toolchain (a C++ compiler); without one the first solve raises.

Every structure's kernels are the same Python functions, so dynamo keeps their compiled
variants in one cache per function (two per structure: static, then dynamic shapes), whose
default limit of 8 a process with several games (a study: the scenario's, the prediction and
the multi-hypothesis games) would hit and then run eagerly. The first use therefore raises
``torch._dynamo.config.recompile_limit`` to at least ``RECOMPILE_LIMIT``.
"""
from __future__ import annotations

import functools

import torch

from . import assembly
from .game import GameStructure
from .newton import newton_matrix


#: the Newton matrix of batches up to this size is compiled, larger ones run eagerly
NEWTON_MAX_BATCH = 4
#: compiled variants dynamo keeps per kernel function (see the module docstring)
RECOMPILE_LIMIT = 64


def pass_kernels(struct: GameStructure):
    """``(evaluate, newton_matrix)`` of ``struct``, compiled once per structure: called as
    ``evaluate(x0, theta, U, lam, s)`` and ``newton_matrix(lin)``."""
    key = ("compiled-pass-kernels",)
    k = struct._device_cache.get(key)
    if k is None:
        _raise_recompile_limit()
        evaluate = torch.compile(functools.partial(assembly.evaluate, struct))
        small, eager = torch.compile(functools.partial(newton_matrix, struct)), functools.partial(newton_matrix, struct)

        def newton(lin):
            return small(lin) if lin.G.shape[0] <= NEWTON_MAX_BATCH else eager(lin)

        k = struct._device_cache[key] = (evaluate, newton)
    return k


def eager_kernels(struct: GameStructure):
    """The same two kernels, not compiled."""
    return functools.partial(assembly.evaluate, struct), functools.partial(newton_matrix, struct)


def step_kernel(struct: GameStructure, newton_step):
    """``newton_step`` (the interior-point direction from a factorized Newton matrix, called
    with the structure first), compiled once per structure."""
    key = ("compiled-newton-step",)
    k = struct._device_cache.get(key)
    if k is None:
        _raise_recompile_limit()
        k = struct._device_cache[key] = torch.compile(newton_step)
    return k


def _raise_recompile_limit() -> None:
    import torch._dynamo

    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, RECOMPILE_LIMIT)
