"""Maximum-likelihood inverse games: the R-MLE and BP-MLE baselines.

The estimate of the hidden parameters minimizes the squared error between the observed
window and the window the game predicts from the state before it (unweighted by default; with
``MLEConfig.feature_weights``, each feature's errors weighted, e.g. by the inverse variance of
its observation noise, ``noise_feature_weights``)
(``observation_model.predict_window``), batched over all instances at once, by
Gauss-Newton (Levenberg-Marquardt) steps whose Jacobian is the solver's forward-mode
derivative (the default, ``MLEConfig.method``), or by the paper's gradient descent through
the solver: 10 steps per call, step size 2.1e-2, every gradient entry clipped to +-50, the
estimate clamped to the scenario's box of hidden parameters after each step. A call
continues from the previous call's estimate (warm start), and the game solves inside a call
warm-start from the previous step's solution.

Initial guesses: uniform in the box (R-MLE) or samples of the VAE's learned prior (BP-MLE).
Instances whose solve did not converge keep their estimate for that step; the inner solves
are therefore capped (``DEFAULT_SOLVER``: tolerance 1e-5, 12 iterations, no retry) instead of chasing the few
instances that a poor estimate makes hard, which would stall the whole batch. The prediction
horizon is the VAE's (``observation_model``), so both see the same observation model. Observations are
the scenario's observed features (the VAE's); the reference's MLE observed the positions and
headings of both players, a superset that the window of the intersection nearly covers.

``MLEConfig`` also describes the reference's variant (the evaluation profile "original"):
both players' positions and headings observed, the humans' window-start state estimated
too, early stopping, gradients of unconverged solves used, clamping before each step, the
robot's own goal stepped as well. The defaults are the project's MLE, run by the same code
as before these settings existed (``MLEstimator._update``).
"""
from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass

import numpy as np
import torch
from bayes_inverse.solver import GameSolution, SolverOptions, WarmStart, solution_jacobian

from bayes_inverse import seeding

from .observation_model import OBSERVATIONS, observation_features, predict_window, prediction_game
from .vae_config import noise_feature_variances

Tensor = torch.Tensor


METHODS = ("gradient", "gauss-newton")

#: inner solves of the gradient steps: a gradient for descent needs less accuracy than a plan,
#: so a looser tolerance, capped iterations and no cold retry (a failed instance skips a step)
DEFAULT_SOLVER = SolverOptions(tol=1e-5, max_iter=12, retry=False)


@dataclass(frozen=True)
class MLEConfig:
    """Step settings and the variant of the MLE; the defaults are the project's MLE, the other
    values reproduce the reference's (``evaluation profile "original"``, ``mle.jl``).

    Attributes:
        lr, steps, grad_clip: step size, gradient steps per call, clip of every gradient entry.
        observe: ``"scenario"`` (the scenario's observed features, the VAE's) or
            ``"positions_headings"`` (every player's position and heading: the reference's
            ``(px, py, th)`` of both players); see ``observation_model.OBSERVATIONS``.
        clamp: ``"after_step"`` (the estimate is clamped to the box after each step and
            returned clamped) or ``"before_step"`` (clamped before each step, returned as the
            last step left it, as the reference does).
        start_state_lr: > 0: the humans' states at the window start are estimated too, by
            steps of this size (the robot's own state stays), starting from the observed
            state at every call (0: not estimated).
        start_state_clip: every entry of the start-state gradient is clipped to +-this.
        stop_below: > 0: an instance stops when the norms of its parameter and start-state
            updates are both below this (0: never stops early).
        max_failed_solves: > 0: an instance stops after this many failed inner solves in a row.
        unconverged_gradients: take the gradient of unconverged inner solves too (default:
            such an instance keeps its estimate for that step).
        step_known: the known parameters (the robot's own) take the gradient steps too, each
            from their true value; ``update(..., with_known=True)`` returns them as the last
            step left them (the reference differentiates its whole parameter vector and plans
            with it, resetting the robot's goal only before each step).
        method: ``"gauss-newton"`` (the default): ``gn_steps`` Levenberg-Marquardt steps on
            the misfit, the
            window's residual differentiated by the solver's forward mode
            (``solver.solution_jacobian``: one bordered solve per step for all 1-6 hidden
            parameters), each step projected onto the box and taken only where it lowers the
            misfit (its damping then divided by 10, else multiplied by 10); each candidate's
            solve starts from the first-order prediction of its solution, and again from the
            current solution where that fails. Only with the default variant settings.
            ``"gradient"``: ``steps`` clipped gradient steps (the paper's and the reference's;
            the ``original`` profile's), the only method of the other variants.
        gn_steps, gn_damping: Levenberg-Marquardt steps per call and the initial damping
            (relative to the diagonal of ``J^T J``).
        feature_weights: one weight > 0 per observed feature multiplying its squared errors
            (``()``: all 1, the unweighted misfit); ``noise_feature_weights`` makes them from
            the observation noise's standard deviations.
    """

    lr: float = 2.1e-2  #: gradient step size
    steps: int = 10  #: gradient steps per call
    grad_clip: float = 50.0  #: every gradient entry is clipped to [-grad_clip, grad_clip]
    observe: str = "scenario"
    clamp: str = "after_step"
    start_state_lr: float = 0.0
    start_state_clip: float = 10.0
    stop_below: float = 0.0
    max_failed_solves: int = 0
    unconverged_gradients: bool = False
    step_known: bool = False
    method: str = "gauss-newton"
    gn_steps: int = 2
    gn_damping: float = 1e-3
    feature_weights: tuple = ()

    def __post_init__(self):
        if self.observe not in OBSERVATIONS:
            raise ValueError(f"MLEConfig.observe must be one of {OBSERVATIONS}, got {self.observe!r}")
        if self.clamp not in ("after_step", "before_step"):
            raise ValueError(f"MLEConfig.clamp must be 'after_step' or 'before_step', got {self.clamp!r}")
        if self.start_state_lr < 0 or self.stop_below < 0 or self.max_failed_solves < 0:
            raise ValueError("MLEConfig.start_state_lr, stop_below and max_failed_solves must be >= 0")
        if self.method not in METHODS:
            raise ValueError(f"MLEConfig.method must be one of {METHODS}, got {self.method!r}")
        if self.gn_steps < 1 or self.gn_damping <= 0:
            raise ValueError(f"MLEConfig needs gn_steps >= 1 and gn_damping > 0, got {self.gn_steps}, {self.gn_damping}")
        w = tuple(self.feature_weights)
        if any(isinstance(v, bool) or not isinstance(v, numbers.Real) or not 0 < v < float("inf") for v in w):
            raise ValueError(f"MLEConfig.feature_weights must be finite numbers > 0 (one per feature), got {self.feature_weights!r}")
        object.__setattr__(self, "feature_weights", tuple(float(v) for v in w))
        if self.method == "gauss-newton" and not _default_variant(self):
            raise ValueError("MLEConfig.method 'gauss-newton' works with the default variant settings only "
                             "(clamp='after_step', no start-state estimate, early stop, unconverged gradients or step_known)")


def noise_feature_weights(noise_std) -> tuple[float, ...]:
    """MLE feature weights from the observation noise's standard deviations ``(F,)``: the inverse
    variances, relative to the least noisy noisy feature's, so equal noise on every noisy
    feature gives the unweighted misfit; exact features (std 0, such as the robot's own) get
    that feature's weight, 1."""
    std = np.asarray(noise_std, dtype=np.float64).reshape(-1)
    if std.size == 0 or not np.isfinite(std).all() or (std < 0).any():
        raise ValueError(f"noise_feature_weights needs finite standard deviations >= 0, got {std.tolist()}")
    if not (std > 0).any():
        return tuple(1.0 for _ in std)
    v = noise_feature_variances(std, np.ones_like(std))  # in the features' own units, exact ones at the least
    return tuple(float(min(v) / x) for x in v)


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
        #: what the estimator observes of states ``(..., n)``: windows passed to ``update`` are these features
        self.observe = observation_features(scenario, self.config.observe)
        mask = torch.ones(scenario.state_dim, dtype=torch.float64)
        mask[scenario.state_slice(scenario.robot)] = 0
        self._human_states = mask  # the start-state entries that are estimated
        self._weights = None  # (F,) the features' weights, None: unweighted
        if self.config.feature_weights:
            F = self.observe(torch.zeros(1, scenario.state_dim, dtype=torch.float64)).shape[-1]
            if len(self.config.feature_weights) != F:
                raise ValueError(f"MLEConfig.feature_weights must have one weight per observed feature ({F}), "
                                 f"got {len(self.config.feature_weights)}")
            self._weights = torch.tensor(self.config.feature_weights, dtype=torch.float64)

    def uniform_guess(self, batch: int, generator=None) -> Tensor:
        """R-MLE initial guesses ``(B, h)``: uniform in the box (``generator``: a
        ``torch.Generator`` or ``EpisodeStreams``)."""
        u = seeding.rand(generator, batch, len(self.low), dtype=torch.float64)
        return self.low + (self.high - self.low) * u

    def clamp(self, est: Tensor) -> Tensor:
        return torch.maximum(torch.minimum(est, self.high.to(est)), self.low.to(est))

    def loss(self, est: Tensor, windows: Tensor, before: Tensor, theta_known: Tensor, warm_start=None):
        """Per-instance squared observation error ``(B,)`` and the game solution."""
        pred, sol = predict_window(self.scenario, est, before, theta_known, warm_start, self.solver_options,
                                   self.prediction_horizon, features=self.observe,
                                   unconverged_gradients=self.config.unconverged_gradients)
        err = pred - torch.as_tensor(windows, dtype=pred.dtype)
        sq = err**2 if self._weights is None else err**2 * self._weights.to(err)
        return sq.sum((-1, -2)), sol

    def update(self, est: Tensor, windows: Tensor, before: Tensor, theta_known: Tensor, steps: int | None = None,
               warm_start=None, with_known: bool = False):
        """``steps`` gradient steps from ``est (B, h)``; returns ``(estimate, loss (B,), solution)``
        with the loss and solution at the returned estimate's last evaluation (per instance:
        an instance that stopped early keeps those of its last step). ``windows (B, W, F)``
        are features ``self.observe`` of the observed states. ``with_known``: a fourth entry,
        the known parameters ``(B, p)`` to plan with (``theta_known`` unless ``step_known``)."""
        cfg = self.config
        if cfg.method == "gauss-newton":
            n = cfg.gn_steps if steps is None else steps
            est, loss, sol = self._gauss_newton(est, windows, before, theta_known, n, warm_start)
            return (est, loss, sol, theta_known) if with_known else (est, loss, sol)
        n = cfg.steps if steps is None else steps
        if self._variant_is_default():
            est, loss, sol = self._update(est, windows, before, theta_known, n, warm_start)
            return (est, loss, sol, theta_known) if with_known else (est, loss, sol)
        return self._update_variant(est, windows, before, theta_known, n, warm_start, with_known)

    def _variant_is_default(self) -> bool:
        return _default_variant(self.config)

    def residual_jacobian(self, est: Tensor, windows: Tensor, before: Tensor, theta_known: Tensor, warm_start=None,
                          jacobian: bool = True):
        """The window's residual ``r = predicted - observed`` flattened ``(B, W F)``, its
        Jacobian with respect to the hidden parameters ``(B, W F, h)`` (forward mode, zero
        where the solve did not converge; ``None`` without ``jacobian``) and the game
        solution, at ``est (B, h)``."""
        r, J, sol, _ = self._residual_jacobian(est, windows, before, theta_known, warm_start, jacobian)
        return r, J, sol

    def _residual_jacobian(self, est, windows, before, theta_known, warm_start=None, jacobian: bool = True):
        """``residual_jacobian`` and the solution's tangents ``d U* / d est (B, M, h)`` (or ``None``)."""
        est = torch.as_tensor(est, dtype=torch.float64).detach()
        before = torch.as_tensor(before, dtype=torch.float64)
        known = torch.as_tensor(theta_known, dtype=torch.float64)
        with torch.no_grad():
            pred, sol = predict_window(self.scenario, est, before, known, warm_start, self.solver_options,
                                       self.prediction_horizon, features=self.observe)
        B, W, F = pred.shape
        scale = None if self._weights is None else self._weights.to(pred).sqrt().repeat(W)  # (W F,)
        r = (pred - torch.as_tensor(windows, dtype=pred.dtype)).reshape(B, W * F)
        if scale is not None:
            r = r * scale
        if not jacobian:
            return r, None, sol, None
        theta = self.scenario.with_hidden(known, est)
        tan = solution_jacobian(self.game, before, theta, sol, columns=self.scenario.hidden_indices)
        window = sol.states[:, 1:W + 1].detach()
        cols = [torch.func.jvp(self.observe, (window,), (tan.states[:, 1:W + 1, :, j],))[1].reshape(B, W * F)
                for j in range(tan.states.shape[-1])]
        J = torch.stack(cols, -1)
        if scale is not None:
            J = J * scale[:, None]
        J = torch.where(tan.valid[:, None, None], J, torch.zeros_like(J))
        return r, J, sol, tan.unknowns

    def _retry(self, rows, out, cand, windows, before, theta_known, sol, jacobian):
        """``out`` (residual, Jacobian, solution, tangents) with the instances ``rows`` re-solved
        from ``sol`` (their current solution) instead of the predicted start."""
        idx = rows.nonzero().squeeze(-1)
        sub = lambda v: torch.as_tensor(v)[idx]  # noqa: E731
        part = self._residual_jacobian(cand[idx], sub(windows), sub(before), sub(theta_known),
                                       warm_start=_take(sol.warm_start(), idx), jacobian=jacobian)
        r, J, full_sol, dU = out
        r = r.clone()
        r[idx] = part[0]
        if jacobian:
            J, dU = J.clone(), dU.clone()
            J[idx], dU[idx] = part[1], part[3]
        return r, J, _put(full_sol, idx, part[2]), dU

    def _gauss_newton(self, est, windows, before, theta_known, steps, warm_start):
        """Levenberg-Marquardt on the window's misfit (``MLEConfig.method``), batched: every
        instance takes its own damped, box-projected step, kept only where it lowers the misfit."""
        cfg = self.config
        est = self.clamp(torch.as_tensor(est, dtype=torch.float64).detach())
        r, J, sol, dU = self._residual_jacobian(est, windows, before, theta_known, warm_start)
        loss = (r ** 2).sum(-1)
        ok = sol.converged & torch.isfinite(loss)
        damping = torch.full_like(loss, cfg.gn_damping)
        h = est.shape[-1]
        eye = torch.eye(h, dtype=est.dtype)
        for k in range(steps):
            JtJ = J.transpose(1, 2) @ J
            g = (J.transpose(1, 2) @ r[..., None]).squeeze(-1)
            # parameters at a bound whose descent direction points out of the box stay there
            # (a projected step would otherwise be cut, fail to descend and only raise the damping)
            low, high = self.low.to(est), self.high.to(est)
            free = ~(((est <= low) & (g > 0)) | ((est >= high) & (g < 0)))
            pair = free[:, :, None] & free[:, None, :]
            diag = torch.diagonal(JtJ, dim1=-2, dim2=-1).clamp(min=1e-12)
            A = JtJ + damping[:, None, None] * torch.diag_embed(diag) + 1e-12 * eye
            A = torch.where(pair, A, torch.zeros_like(A)) + torch.diag_embed((~free).to(A.dtype))
            delta = torch.linalg.solve(A, -(g * free)[..., None]).squeeze(-1)
            delta = torch.where(ok[:, None] & torch.isfinite(delta), delta, torch.zeros_like(delta))
            cand = self.clamp(est + delta)
            last = k == steps - 1  # the last candidate's Jacobian is not needed
            # the candidate's solve starts from the first-order prediction of its solution
            # (the tangents along the step), not from the current one
            warm = sol.warm_start()
            warm = WarmStart(warm.U + (dU @ (cand - est)[..., None]).squeeze(-1), warm.slacks, warm.multipliers,
                             warm.valid)
            r2, J2, sol2, dU2 = self._residual_jacobian(cand, windows, before, theta_known, warm_start=warm,
                                                        jacobian=not last)
            again = ok & ~sol2.converged  # the prediction can start a solve off its path: from the current one then
            if again.any():
                r2, J2, sol2, dU2 = self._retry(again, (r2, J2, sol2, dU2), cand, windows, before, theta_known, sol,
                                                not last)
            loss2 = (r2 ** 2).sum(-1)
            better = ok & sol2.converged & torch.isfinite(loss2) & (loss2 < loss)
            est = torch.where(better[:, None], cand, est)
            r = torch.where(better[:, None], r2, r)
            if not last:
                J = torch.where(better[:, None, None], J2, J)
                dU = torch.where(better[:, None, None], dU2, dU)
            loss = torch.where(better, loss2, loss)
            sol = _where(better, sol2, sol)
            damping = torch.where(better, damping / 10, damping * 10).clamp(1e-12, 1e12)
        return est, loss, sol

    def _update(self, est, windows, before, theta_known, steps, warm_start):
        """The project's MLE: steps from the clamped estimate, clamped after each."""
        cfg = self.config
        est = self.clamp(torch.as_tensor(est, dtype=torch.float64).detach())
        sol, loss = warm_start, None
        for _ in range(steps):
            e = est.clone().requires_grad_()
            loss, sol = self.loss(e, windows, before, theta_known, warm_start=sol)
            (grad,) = torch.autograd.grad(loss.sum(), e)
            grad = torch.where(sol.converged[:, None] & torch.isfinite(grad), grad, torch.zeros_like(grad))
            est = self.clamp(est - cfg.lr * grad.clamp(-cfg.grad_clip, cfg.grad_clip))
            loss = loss.detach()
        return est, loss, sol

    def _update_variant(self, est, windows, before, theta_known, steps, warm_start, with_known):
        """The other variants (``MLEConfig``); one loop of the reference's ``interactive_inference_by_backprop``
        per instance, batched: instances that stop keep their estimate, loss and solution, and
        leave the batch (the later steps solve the games of the active instances only; an
        instance's solve does not depend on its batch-mates, so the estimates are those of the
        masked loop up to rounding, which the stop threshold can amplify: see ``docs/benchmarks.md``)."""
        cfg = self.config
        est = torch.as_tensor(est, dtype=torch.float64).detach()
        if cfg.clamp == "after_step":
            est = self.clamp(est)
        known0 = torch.as_tensor(theta_known, dtype=torch.float64).detach()
        known = known0.clone()
        x0 = torch.as_tensor(before, dtype=torch.float64).detach().clone()
        windows = torch.as_tensor(windows)
        B = est.shape[0]
        active = torch.ones(B, dtype=torch.bool)
        failed = torch.zeros(B, dtype=torch.long)
        sol, loss = warm_start, torch.zeros(B, dtype=torch.float64)
        human = self._human_states.to(x0)
        for _ in range(steps):
            if not active.any():
                break
            idx = active.nonzero().squeeze(-1)
            full = bool(active.all())
            sub = (lambda v: v) if full else (lambda v: v[idx])
            if cfg.clamp == "before_step":
                est = torch.where(active[:, None], self.clamp(est), est)
            if cfg.step_known:  # the robot's own parameters: reset before every step
                known = torch.where(active[:, None], known0, known)
            e = sub(est).clone().requires_grad_()
            k = sub(known).clone().requires_grad_(cfg.step_known)
            x = sub(x0).clone().requires_grad_(cfg.start_state_lr > 0)
            warm = sol if full or sol is None else _take(sol, idx)
            new_loss, new_sol = self.loss(e, sub(windows), x, k, warm_start=warm)
            wrt = [e] + ([k] if cfg.step_known else []) + ([x] if cfg.start_state_lr > 0 else [])
            grads = list(torch.autograd.grad(new_loss.sum(), wrt))
            usable = torch.ones(len(idx), dtype=torch.bool) if cfg.unconverged_gradients else new_sol.converged
            grads = [torch.where(usable[:, None] & torch.isfinite(g), g, torch.zeros_like(g)) for g in grads]
            step = torch.zeros_like(est)
            step[idx] = cfg.lr * grads.pop(0).clamp(-cfg.grad_clip, cfg.grad_clip)
            step_known = torch.zeros_like(known)
            if cfg.step_known:
                step_known[idx] = cfg.lr * grads.pop(0).clamp(-cfg.grad_clip, cfg.grad_clip)
            step_x = torch.zeros_like(x0)
            if cfg.start_state_lr > 0:
                step_x[idx] = cfg.start_state_lr * (grads.pop(0) * human).clamp(-cfg.start_state_clip, cfg.start_state_clip)
            converged = torch.zeros(B, dtype=torch.bool)
            converged[idx] = new_sol.converged
            failed = torch.where(active, torch.where(converged, torch.zeros_like(failed), failed + 1), failed)
            stop = torch.zeros(B, dtype=torch.bool)
            if cfg.stop_below:
                norm = torch.cat((step, step_known), -1).norm(dim=-1)
                stop |= (norm < cfg.stop_below) & (step_x.norm(dim=-1) < cfg.stop_below)
            if cfg.max_failed_solves:
                stop |= failed >= cfg.max_failed_solves
            # this step's loss and solution for the instances that took it; those that stop take no update
            sol = new_sol if full or not isinstance(sol, GameSolution) else _put(sol, idx, new_sol)
            loss = loss.clone()
            loss[idx] = new_loss.detach()
            go = (active & ~stop)[:, None]
            est = torch.where(go, est - step, est)
            if cfg.clamp == "after_step":
                est = self.clamp(est)
            known = torch.where(go, known - step_known, known)
            x0 = torch.where(go, x0 - step_x, x0)
            active = active & ~stop
        return (est, loss, sol, known) if with_known else (est, loss, sol)


def _default_variant(c: MLEConfig) -> bool:
    return (c.clamp == "after_step" and not c.start_state_lr and not c.stop_below and not c.max_failed_solves
            and not c.unconverged_gradients and not c.step_known)


def _where(mask: Tensor, a: GameSolution, b: GameSolution) -> GameSolution:
    """Per instance ``a`` where ``mask`` else ``b`` (detached)."""
    out = {}
    for f in dataclasses.fields(GameSolution):
        x, y = getattr(a, f.name).detach(), getattr(b, f.name).detach()
        out[f.name] = torch.where(mask.view(-1, *([1] * (x.ndim - 1))), x, y)
    return GameSolution(**out)


def _take(sol, idx: Tensor):
    """The rows ``idx`` of a ``GameSolution`` or ``WarmStart``."""
    return type(sol)(**{f.name: None if getattr(sol, f.name) is None else getattr(sol, f.name)[idx]
                        for f in dataclasses.fields(sol)})


def _put(full: GameSolution, idx: Tensor, part: GameSolution) -> GameSolution:
    """``full`` with rows ``idx`` replaced by ``part`` (detached)."""
    out = {}
    for f in dataclasses.fields(GameSolution):
        v = getattr(full, f.name).detach().clone()
        v[idx] = getattr(part, f.name).detach()
        out[f.name] = v
    return GameSolution(**out)
