"""Solver options and the batched solution record."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import IntEnum

import torch

Tensor = torch.Tensor


class Status(IntEnum):
    """Per-instance outcome of a solve."""

    CONVERGED = 0
    #: the first attempt failed (e.g. from a poor warm start) and the cold retry converged
    CONVERGED_AFTER_RETRY = 1
    #: iteration limit reached on every attempt; the returned iterate is the last one
    MAX_ITERATIONS = 2
    #: NaN/inf or a singular Newton matrix that regularization did not cure
    NUMERICAL_FAILURE = 3


@dataclass(frozen=True)
class Attempt:
    """Settings of one cold retry (see ``SolverOptions.retries``)."""

    barrier: str = "mehrotra"
    mu_init: float = 0.2
    max_iter: int = 25
    damping: bool = False
    tau: float | None = None  #: fraction-to-the-boundary factor (None: ``SolverOptions.tau``)

    def __post_init__(self):
        if self.barrier not in ("mehrotra", "monotone"):
            raise ValueError(f"barrier must be 'mehrotra' or 'monotone', got {self.barrier!r}")
        if self.mu_init <= 0 or self.max_iter < 1:
            raise ValueError(f"an attempt needs mu_init > 0 and max_iter >= 1, got {self.mu_init}, {self.max_iter}")
        if self.tau is not None and not 0 < self.tau < 1:
            raise ValueError(f"tau must be in (0, 1), got {self.tau}")


#: measured on 4-player closed-loop failures, B-PinE's failed multi-hypothesis solves and cold
#: 4-player / multi-hypothesis pools (``docs/solver.md``, reliability): a damped
#: predictor-corrector from a more centred start solves most instances the first attempt
#: leaves, the monotone rule with a more cautious step to the boundary most of the rest
DEFAULT_RETRIES = (Attempt("mehrotra", mu_init=3.0, max_iter=25, damping=True),
                   Attempt("monotone", mu_init=1.0, max_iter=40, tau=0.95))


@dataclass(frozen=True)
class SolverOptions:
    """Interior-point options. Residuals are infinity norms of the KKT conditions.

    Attributes:
        tol: convergence tolerance on ``max(|G|, |c - s|, s * lam)`` per instance.
        max_iter: iteration limit of the first attempt (the predictor-corrector converges in
            6-9 iterations on the intersection; an instance still going at 25 has usually stalled).
        mu_init: initial barrier parameter of a cold start.
        mu_init_warm: initial barrier parameter of a warm start (small, so warm starts stay warm).
        slack_floor: initial slacks are max(c(U0), slack_floor).
        multiplier_floor: warm-started multipliers are clamped below at this value.
        tau: fraction-to-the-boundary factor.
        barrier: "mehrotra" (predictor-corrector, adaptive mu) or "monotone" (mu shrinks by
            ``mu_decrease`` whenever the barrier problem is solved to ``10 mu``).
        mu_decrease: factor of the monotone rule.
        retry: retry unconverged instances from cold starts, one ``Attempt`` of ``retries``
            after the other (barrier rule, initial barrier, iteration limit, damping). A retry
            starts as soon as the previous attempt stalls, fails numerically or hits its
            iteration limit, inside the same batched loop.
        stall_alpha, stall_steps: an attempt has stalled after ``stall_steps`` consecutive
            steps shorter than ``stall_alpha`` (the iterate is jammed against a bound).
        regularization: diagonal added to the Newton matrix of instances whose LU is singular.
        differentiate_unconverged: give instances that stopped at their iteration limit the
            implicit derivatives of their last iterate too (default: zero gradient; the
            reference's MLE differentiated whatever its solver returned). Numerical failures
            always get zero gradient.
        damping: Levenberg-Marquardt damping of the first attempt's Newton matrix (retries
            have their own flag), per instance: a step shorter
            than ``damping_below`` (the boundary cut a direction that wanted to go far, typical
            of indefinite players' problems far from equilibrium) multiplies the damping by 10
            (starting at ``damping_min``, at most ``damping_max``; relative to the mean
            magnitude of the diagonal), a step longer than ``damping_above`` divides it by 10
            (below ``damping_min`` it is 0: plain Newton steps near the solution).
        compile: run the forward passes' evaluation, Newton matrix and direction as ``torch.compile``d
            kernels (``solver/compiled.py``): faster for single environments and small batches,
            slower for large ones; compiles on the first solve of each game structure (needs a
            C++ compiler). Results agree with the eager kernels to rounding.
    """

    tol: float = 1e-6
    max_iter: int = 25
    mu_init: float = 0.2
    mu_init_warm: float = 1e-4
    slack_floor: float = 0.1
    multiplier_floor: float = 1e-8
    tau: float = 0.995
    barrier: str = "mehrotra"
    mu_decrease: float = 0.2
    retry: bool = True
    retries: tuple[Attempt, ...] = DEFAULT_RETRIES
    stall_alpha: float = 1e-3
    stall_steps: int = 3
    regularization: float = 1e-8
    differentiate_unconverged: bool = False
    damping: bool = True
    damping_min: float = 1e-3
    damping_max: float = 1e3
    damping_below: float = 0.1
    damping_above: float = 0.5
    compile: bool = False

    def __post_init__(self):
        if self.barrier not in ("mehrotra", "monotone"):
            raise ValueError(f"barrier must be 'mehrotra' or 'monotone', got {self.barrier!r}")
        if not 0 < self.tau < 1:
            raise ValueError(f"tau must be in (0, 1), got {self.tau}")
        if self.tol <= 0 or self.max_iter < 1:
            raise ValueError(f"tol must be positive and max_iter >= 1, got {self.tol}, {self.max_iter}")

    def replace(self, **changes) -> SolverOptions:
        """A copy with ``changes``; unknown option names raise ``ValueError``."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = set(changes) - names
        if unknown:
            raise ValueError(f"unknown solver options {sorted(unknown)}; options are {sorted(names)}")
        return dataclasses.replace(self, **changes)


@dataclass
class WarmStart:
    """An initial iterate: free controls ``U (B, M)``, slacks and multipliers ``(B, T, nc)``;
    rows where the optional mask ``valid (B,)`` is False start cold instead."""

    U: Tensor
    slacks: Tensor | None = None
    multipliers: Tensor | None = None
    valid: Tensor | None = None


@dataclass
class GameSolution:
    """Batched solve result.

    Attributes:
        states: ``(B, T+1, n_total)`` joint states ``x_0 .. x_T`` (bodies concatenated).
        controls: ``(B, T, m_total)`` joint controls ``u_0 .. u_{T-1}``.
        unknowns: ``(B, M)`` free controls (what the solver iterates on).
        slacks, multipliers: ``(B, T, nc)`` constraint slacks and multipliers.
        converged: ``(B,)`` bool; ``status``: ``(B,)`` ``Status`` codes.
        iterations: ``(B,)`` Newton iterations over all attempts.
        residual: ``(B,)`` final KKT residual.
    """

    states: Tensor
    controls: Tensor
    unknowns: Tensor
    slacks: Tensor
    multipliers: Tensor
    converged: Tensor
    status: Tensor
    iterations: Tensor
    residual: Tensor

    @property
    def batch_size(self) -> int:
        return self.states.shape[0]

    def warm_start(self, only_converged: bool = True) -> WarmStart:
        """This solution as an initial iterate; unconverged instances start cold unless
        ``only_converged`` is False."""
        valid = self.converged.clone() if only_converged else None
        return WarmStart(self.unknowns.detach(), self.slacks.detach(), self.multipliers.detach(), valid)

    def status_counts(self) -> dict[str, int]:
        return {s.name: int((self.status == s).sum()) for s in Status}
