"""The observation model shared by the VAE and the MLE baselines.

``predict_window`` solves the scenario's game from the state just before a window with the
robot's known parameters and a candidate for the hidden ones, and returns what the robot
would have observed: the features of the equilibrium states ``x_{k+1} .. x_{k+W}``.
Gradients flow to the hidden parameters (and the known ones) through the solver's implicit
derivatives.

Prediction horizon: the observed windows come from receding-horizon play, re-planned every
step, while the prediction is one open-loop plan. A plan whose horizon ends with the window
brakes and turns toward its goal in its last steps, which the closed loop never does; a plan
a few steps longer than the window matches the closed loop far better in its first ``W``
steps. Measured on 256 held-out intersection windows at the true parameters: mean squared
feature error 0.17 with a 15-step plan (median 1.1e-3), 0.029 with a 20-step plan (median
1.1e-5). ``prediction_game(scenario, horizon)`` builds the scenario's game with another
horizon (the stage costs and constraints are time-invariant, so it is the same game, longer).

Closed-loop prediction (``rollout_window``): the receding-horizon play the windows come from,
the episodes' own simulation (``BatchedSimulation`` with no external player) run for the
window's steps: every player re-plans the scenario's game each step from the state it reached,
warm-started by the last plan shifted, and brakes where its solve failed. At the true
parameters it reproduces the data's windows up to the solver's tolerance, where one open-loop
plan does not: its best fit of a parameter is then off the truth
(``research/likelihood_bias.py``). ``W`` solves of the scenario's horizon per window, forward
only (no gradients through the re-plans).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from bayes_inverse.envs.core import BOUND_TOLERANCE, BatchedSimulation
from bayes_inverse.solver import GameSolution, SolverOptions, TrajectoryGame, WarmStart, solve

Tensor = torch.Tensor

#: what an observation model observes of the states: ``"scenario"``, the scenario's observed
#: features (the VAE's); ``"positions_headings"``, the position and heading of every player
#: (``px, py, th`` of planar models, ``p`` of 1-D ones), as the reference's MLE observed
OBSERVATIONS = ("scenario", "positions_headings")


def robust_log_components(err: Tensor, likelihood_variance: float, outlier_share: float,
                          outlier_variance: float) -> tuple[Tensor, Tensor]:
    """The robust observation model's two terms ``(narrow, broad)`` ``(...)`` of each window's
    residuals ``err (..., W, F)`` (``VAEConfig.outlier_share = eps > 0``): ``log(1 - eps) -
    ||err||^2 / (2 s^2)`` and ``log eps - ||err||^2 / (2 s_o^2) - D / 2 log(s_o^2 / s^2)``
    (``D = W F``), both up to the Gaussian's constant. Their ``logaddexp`` is the window's
    log-likelihood; ``sigmoid(narrow - broad)`` the narrow component's responsibility."""
    sq = (err**2).sum((-1, -2))
    D = err.shape[-1] * err.shape[-2]
    narrow = math.log1p(-outlier_share) - sq / (2 * likelihood_variance)
    broad = (math.log(outlier_share) - sq / (2 * outlier_variance)
             - 0.5 * D * math.log(outlier_variance / likelihood_variance))
    return narrow, broad


def observation_features(scenario, kind: str = "scenario") -> Callable:
    """A function ``states (..., n) -> features (..., F)`` observing ``kind`` (``OBSERVATIONS``)."""
    if kind == "scenario":
        return scenario.observe
    if kind != "positions_headings":
        raise ValueError(f"observations must be one of {OBSERVATIONS}, got {kind!r}")
    idx = []
    for i, d in enumerate(scenario.game.dynamics.subsystems):
        names = d.state_names
        comps = [names.index(c) for c in ("px", "py", "th") if c in names] or [names.index("p")]
        idx += [scenario.game.structure.xoff[i] + c for c in comps]
    return lambda states: states[..., idx]


def prediction_game(scenario, horizon: int = 0) -> TrajectoryGame:
    """The scenario's game with horizon ``horizon`` (0: the scenario's own), made once and kept
    on the scenario's game (``TrajectoryGame.with_horizon``)."""
    if not horizon or horizon == scenario.game.horizon:
        return scenario.game
    if horizon < scenario.window:
        raise ValueError(f"the prediction horizon ({horizon}) must cover the window ({scenario.window})")
    return scenario.game.with_horizon(horizon)


def predict_window(scenario, theta_hidden: Tensor, before: Tensor, theta_known: Tensor,
                   warm_start: WarmStart | GameSolution | None = None,
                   solver_options: SolverOptions | None = None, horizon: int = 0,
                   features: Callable | None = None, unconverged_gradients: bool = False) -> tuple[Tensor, GameSolution]:
    """Predicted window features ``(B, W, F)`` and the game solution.

    ``theta_hidden (B, h)`` replaces the hidden entries of ``theta_known (B, p)``; the game
    (``prediction_game(scenario, horizon)``) is solved from ``before (B, n)``. ``features``
    (default ``scenario.observe``) maps states to what is observed. Gradients reach
    ``theta_hidden``, ``theta_known`` and ``before`` where they require them; the solver gives
    instances whose solve did not converge zero gradient, unless ``unconverged_gradients``
    (the reference's MLE differentiated whatever its solver returned): then their last iterate
    gets the implicit derivatives too (numerical failures still get none).
    """
    theta = scenario.with_hidden(theta_known.to(torch.float64), theta_hidden.to(torch.float64))
    game = prediction_game(scenario, horizon)
    opts = solver_options or SolverOptions()
    if unconverged_gradients:
        opts = opts.replace(differentiate_unconverged=True)
    sol = solve(game, before.to(torch.float64), theta, warm_start=warm_start, options=opts)
    W = scenario.window
    if sol.states.shape[1] < W + 1:
        raise ValueError(f"the game's horizon ({sol.states.shape[1] - 1}) is shorter than the window ({W})")
    return (features or scenario.observe)(sol.states[:, 1 : W + 1]), sol


class Rollout(NamedTuple):
    """What a closed-loop prediction reports per window ``(B,)``."""

    converged: Tensor  #: bool: every re-plan's solve converged
    fallback_steps: Tensor  #: steps on which a failed solve made the players brake
    step_iterations: Tensor  #: ``(B, W)``: each re-plan's solver iterations

    @property
    def iterations(self) -> Tensor:
        """The re-plans' solver iterations, summed ``(B,)``."""
        return self.step_iterations.sum(-1)


def rollout_window(scenario, theta_hidden: Tensor, before: Tensor, theta_known: Tensor,
                   solver_options: SolverOptions | None = None, features: Callable | None = None) -> tuple[Tensor, Rollout]:
    """Closed-loop predicted window features ``(B, W, F)`` (module docstring) and the rollout's
    report: from ``before (B, n)``, ``W`` steps of the episodes' own simulation
    (``BatchedSimulation`` with no external player, as ``generate_episodes``), every player
    applying the first control of the scenario's game solved with parameters ``theta_known (B,
    p)`` with hidden entries ``theta_hidden (B, h)``. Steps whose solve failed brake (as the
    episodes did), so the prediction is the episodes' process either way; ``converged`` says
    whether any did. Forward only: a ``theta_hidden`` that requires gradients, with gradients
    enabled, is refused."""
    if torch.is_grad_enabled() and any(t.requires_grad for t in (theta_hidden, before, theta_known)):
        raise ValueError("closed-loop prediction is forward only (no gradients through its re-plans); "
                         "call it under torch.no_grad(), or use the open-loop prediction for gradients")
    W = scenario.window
    with torch.no_grad():
        theta = scenario.with_hidden(theta_known.to(torch.float64), theta_hidden.to(torch.float64))
        sim = BatchedSimulation(scenario, before.shape[0], external=(), solver_options=solver_options, device=before.device)
        # a noisy observed start state may lie past a speed bound, where the episodes' own states
        # cannot: such entries start at the bound (within the tolerance nothing changes)
        lo, hi = (torch.as_tensor(b, dtype=torch.float64, device=before.device) for b in sim.state_bounds)
        x0 = before.to(torch.float64)
        x0 = torch.where(x0 > hi + BOUND_TOLERANCE, hi, torch.where(x0 < lo - BOUND_TOLERANCE, lo, x0))
        sim.reset(None, x0=x0, theta=theta)
        iterations = torch.stack([sim.step({}).solver_iterations for _ in range(W)], -1)
        report = Rollout(sim.fallbacks == 0, sim.fallbacks.clone(), iterations)
        return (features or scenario.observe)(sim.states[:, 1 : W + 1]), report
