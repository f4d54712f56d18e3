"""Compiled per-pass kernels of the interior-point solver (``SolverOptions(compile=True)``).

``torch.compile`` (inductor) fuses the many small per-stage operations of the evaluation
(``assembly.evaluate``), of the Newton matrix (``newton.newton_matrix``) and of the
predictor-corrector direction from its factorization (``interior_point._newton_step``: the
constraint products, the two triangular solves, the step to the boundary) into a few
generated loops. That pays where a pass is bound by the overhead of launching operations,
i.e. small batches: on the 2-core CPU of ``docs/benchmarks.md`` (``research/compile_pass.py``,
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

``compiled_solves()`` turns the kernels on for every solve inside a ``with`` block, whatever
each call's options say (a study chunk: the environment's, the agents' and the estimators' own
solves, plugins' included); ``enabled(opts)`` is what the solver asks.
"""
from __future__ import annotations

import contextlib
import contextvars
import functools

import torch

from . import assembly
from .game import GameStructure
from .newton import newton_matrix

#: the Newton matrix of batches up to this size is compiled, larger ones run eagerly
NEWTON_MAX_BATCH = 4
#: compiled variants dynamo keeps per kernel function (see the module docstring)
RECOMPILE_LIMIT = 64

_FORCED = contextvars.ContextVar("bayes_inverse_compiled_solves", default=False)


@contextlib.contextmanager
def compiled_solves(enabled: bool = True):
    """Within the block, every solve runs the compiled kernels (``enabled=False``: as each
    call's ``SolverOptions.compile`` says). Nests; restored on exit, exceptions included."""
    token = _FORCED.set(bool(enabled) or _FORCED.get())
    try:
        yield
    finally:
        _FORCED.reset(token)


def enabled(opts) -> bool:
    """Whether a solve with options ``opts`` runs the compiled kernels."""
    return bool(opts.compile) or _FORCED.get()


def kernel(struct: GameStructure, name: str, fn):
    """``torch.compile(fn)``, made once per structure and ``name`` (kept on the structure)."""
    key = ("compiled-kernel", name)
    k = struct._device_cache.get(key)
    if k is None:
        _raise_recompile_limit()
        k = struct._device_cache[key] = torch.compile(fn)
    return k


def pass_kernels(struct: GameStructure):
    """``(evaluate, newton_matrix)`` of ``struct``, compiled once per structure: called as
    ``evaluate(x0, theta, U, lam, s)`` and ``newton_matrix(lin)`` (eager beyond
    ``NEWTON_MAX_BATCH`` instances)."""
    evaluate = kernel(struct, "evaluate", functools.partial(assembly.evaluate, struct))
    small = kernel(struct, "newton_matrix", functools.partial(newton_matrix, struct))

    def newton(lin):
        return small(lin) if lin.G.shape[0] <= NEWTON_MAX_BATCH else newton_matrix(struct, lin)

    return evaluate, newton


def eager_kernels(struct: GameStructure):
    """The same two kernels, not compiled."""
    return functools.partial(assembly.evaluate, struct), functools.partial(newton_matrix, struct)


def _raise_recompile_limit() -> None:
    import torch._dynamo

    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, RECOMPILE_LIMIT)
