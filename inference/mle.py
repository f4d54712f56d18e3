"""Maximum-likelihood inverse games: the R-MLE and BP-MLE baselines.

The estimate of the hidden parameters minimizes the unweighted squared error between the
observed window and the window the game predicts from the state before it
(``observation_model.predict_window``), by gradient descent through the solver, batched over
all instances at once. Reference settings: 10 steps per call, step size 2.1e-2, every
gradient entry clipped to +-50, the estimate clamped to the scenario's box of hidden
parameters after each step; a call continues from the previous call's estimate (warm start),
and the game solves inside a call warm-start from the previous step's solution.

Initial guesses: uniform in the box (R-MLE) or samples of the VAE's learned prior (BP-MLE).
Instances whose solve did not converge keep their estimate for that step; the inner solves
are therefore capped (``DEFAULT_SOLVER``: tolerance 1e-5, 12 iterations, no retry) instead of chasing the few
instances that a poor estimate makes hard, which would stall the whole batch. The prediction
horizon is the VAE's (``observation_model``), so both see the same observation model. Observations are
the scenario's observed features (the VAE's); the reference's MLE observed the positions and
headings of both players, a superset that the window of the intersection nearly covers.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from bayes_inverse.solver import SolverOptions

from . import streams
from .observation_model import predict_window, prediction_game

Tensor = torch.Tensor


#: inner solves of the gradient steps: a gradient for descent needs less accuracy than a plan,
#: so a looser tolerance, capped iterations and no cold retry (a failed instance skips a step)
DEFAULT_SOLVER = SolverOptions(tol=1e-5, max_iter=12, retry=False)


@dataclass(frozen=True)
class MLEConfig:
    lr: float = 2.1e-2  #: gradient step size
    steps: int = 10  #: gradient steps per call
    grad_clip: float = 50.0  #: every gradient entry is clipped to [-grad_clip, grad_clip]


class MLEstimator:
    """Batched MLE inverse game of one scenario."""

    def __init__(self, scenario, config: MLEConfig | None = None, solver_options: SolverOptions | None = None,
                 prediction_horizon: int = 0):
        self.scenario = scenario
        self.config = config or MLEConfig()
        self.solver_options = solver_options or DEFAULT_SOLVER
        self.prediction_horizon = prediction_horizon
        self.game = prediction_game(scenario, prediction_horizon)
        self.low = torch.as_tensor(scenario.hidden_low, dtype=torch.float64)
        self.high = torch.as_tensor(scenario.hidden_high, dtype=torch.float64)

    def uniform_guess(self, batch: int, generator=None) -> Tensor:
        """R-MLE initial guesses ``(B, h)``: uniform in the box (``generator``: a
        ``torch.Generator`` or ``EpisodeStreams``)."""
        u = streams.rand(generator, batch, len(self.low), dtype=torch.float64)
        return self.low + (self.high - self.low) * u

    def clamp(self, est: Tensor) -> Tensor:
        return torch.maximum(torch.minimum(est, self.high.to(est)), self.low.to(est))

    def loss(self, est: Tensor, windows: Tensor, before: Tensor, theta_known: Tensor, warm_start=None):
        """Per-instance squared observation error ``(B,)`` and the game solution."""
        pred, sol = predict_window(self.scenario, est, before, theta_known, warm_start, self.solver_options,
                                   self.prediction_horizon)
        err = pred - torch.as_tensor(windows, dtype=pred.dtype)
        return (err**2).sum((-1, -2)), sol

    def update(self, est: Tensor, windows: Tensor, before: Tensor, theta_known: Tensor, steps: int | None = None,
               warm_start=None):
        """``steps`` gradient steps from ``est (B, h)``; returns ``(estimate, loss (B,), solution)``
        with the loss and solution at the returned estimate's last evaluation."""
        cfg = self.config
        est = self.clamp(torch.as_tensor(est, dtype=torch.float64).detach())
        sol, loss = warm_start, None
        for _ in range(cfg.steps if steps is None else steps):
            e = est.clone().requires_grad_()
            loss, sol = self.loss(e, windows, before, theta_known, warm_start=sol)
            (grad,) = torch.autograd.grad(loss.sum(), e)
            grad = torch.where(sol.converged[:, None] & torch.isfinite(grad), grad, torch.zeros_like(grad))
            est = self.clamp(est - cfg.lr * grad.clamp(-cfg.grad_clip, cfg.grad_clip))
            loss = loss.detach()
        return est, loss, sol
