"""The paper's planners: receding-horizon game play with an estimate of the hidden parameters.

Every step each planner solves a game from the current joint state (one batched solve over
all episodes, warm-started from its previous plan shifted by one stage) and applies the
robot's first control. They differ in what they plan against:

- ``GT`` (oracle): the true parameters.
- ``B-PinE``: the VAE's posterior (1000 samples) clustered by k-means (k = 2) into weighted
  hypotheses, planned against in a multi-hypothesis game whose robot plan is shared over the
  whole horizon (planning in expectation). Before a full window exists: the learned prior.
- ``B-MAP``: the centre of the heaviest cluster, in the ordinary game.
- ``R-MLE`` / ``BP-MLE``: the MLE inverse game, 2 Gauss-Newton steps (the ``original`` profile: 10 gradient steps) per simulation step warm-
  started from the previous estimate; the first guess uniform in the box or drawn from the
  VAE's learned prior.
- ``St-BP``: one sample of the learned prior at the first planning step, kept.
- ``R-MLE-ref`` / ``BP-MLE-ref`` (ablation): the MLE baselines with the reference's observation
  model, the window predicted by the bare horizon-T game; the default MLE agents predict it
  with the VAE's longer game (``inference/observation_model.py``), as the VAE does.
- ``B-Cont`` (beyond the paper): like B-PinE with a branching time of 5 stages, i.e. a
  contingency plan that commits only to its first 5 controls.

As in the reference, every planner but B-PinE and B-Cont follows the ground-truth plan until
the first full observation window exists (the first 15 steps). If a planner's solve fails for
an episode, the robot brakes (the scenario's safe control) and ``last_step["fallback"]`` says
so; ``last_solution`` is that step's batched ``GameSolution`` (per-instance status, iterations and
residual). Randomness (posterior samples, k-means seeding, initial guesses) comes from one generator
per episode (``EpisodeStreams``), seeded at every ``reset`` from the episode's seed, so an
episode plays the same alone and in any batch.

Settings (``settings.PlannerSettings``; an evaluation profile makes them): every planner takes
``settings=`` (default: the project's own) and reads from it the robot's fallbacks
(``robot_on_failure``; ``gt_on_failure`` while it follows the GT plan, and for B-PinE's first
window), the warm starts (``warm_start_shift``), the VAE checkpoint and the scenario it was
trained for (``model``, ``model_scenario``: the model is loaded for that one, so a model trained
at road width 0.6 plans in a scenario of width 0.45) and, for the MLE agents, the MLE variant
(``mle``, ``mle_solver``, ``mle_prediction_horizon``). ``last_step["fallback"]`` marks every step whose
solve failed, whatever the robot then applied.
"""
from __future__ import annotations

import abc

import numpy as np
import torch
from bayes_inverse.envs.observation import ObservationLayout
from bayes_inverse.inference.belief import Belief, kmeans
from bayes_inverse.inference.mle import DEFAULT_SOLVER as MLE_SOLVER
from bayes_inverse.inference.mle import MLEConfig, MLEstimator
from bayes_inverse.solver import SolverOptions, multi_hypothesis_game, shift_warm_start, solve

from bayes_inverse.seeding import EpisodeStreams

from .base import Agent
from .registry import register
from .settings import PlannerSettings

Tensor = torch.Tensor


class GamePlanner(Agent):
    """Shared machinery: observation parsing, the robot's game solve, warm starts, fallbacks.

    ``act`` plans against ``estimate``'s parameters (the true ones during the GT warm-up) in
    ``planning_game()``; planners that plan in another game than the scenario's (B-PinE's
    multi-hypothesis game) override ``planning_game``, ``game_states`` and ``robot_controls``."""

    uses_gt_warmup = True
    oracle_use = "first window"  #: the GT warm-up reads the truth (``Agent.oracle_use``)
    follows_gt = False  #: plans with the true parameters at every step (GT)
    #: in the first window (no full observation yet) a failed solve is handled like one of the GT plan
    first_window_as_gt = False

    def __init__(self, scenario, seed: int = 0, solver_options: SolverOptions | None = None,
                 settings: PlannerSettings | None = None):
        super().__init__(scenario)
        self.layout = ObservationLayout.of(scenario)
        self.seed = seed
        self.solver_options = solver_options
        if settings is not None and not isinstance(settings, PlannerSettings):
            raise ValueError(f"settings must be a PlannerSettings, got {type(settings).__name__}")
        self.settings = PlannerSettings() if settings is None else settings
        self._warm = None
        self.last_solution = None  #: the latest step's batched solve (``GameSolution``)
        self._generator: EpisodeStreams | None = None
        self._rs = scenario.control_slice(scenario.robot)

    @property
    def generator(self) -> EpisodeStreams:
        """The episodes' random streams (made by ``reset``)."""
        if self._generator is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(obs, info) before act()")
        return self._generator

    def pretrained(self):
        """The shipped VAE the settings name (``model``), for the scenario it was trained for
        (``model_scenario``)."""
        return self.settings.pretrained(self.scenario)

    # -- helpers --------------------------------------------------------------------------
    def parse(self, obs: np.ndarray) -> dict:
        obs = torch.as_tensor(np.asarray(obs), dtype=torch.float64)
        return dict(self.layout.split(obs), obs=obs)

    def known(self, p: dict) -> Tensor:
        """Full parameter vectors ``(B, p)`` of what the robot knows (the observation's ``known``
        field), the hidden entries 0."""
        return self.layout.known_parameters(p["obs"], self.scenario.game.param_dim)

    def truth(self, info: dict) -> Tensor:
        """The oracle channel (``info["oracle"]["true_parameters"]``, of an environment made with
        ``oracle=True``): read only by GT and by the GT warm-up of the first window that the
        reference prescribes for every planner but B-PinE (``oracle_use``)."""
        oracle = info.get("oracle") if isinstance(info, dict) else None
        if oracle is None:
            raise ValueError(f"{type(self).__name__} reads the true parameters ({self.oracle_use}): make the environment "
                             f"with oracle=True (the study's harness does so for agents that declare oracle_use)")
        return torch.as_tensor(np.asarray(oracle["true_parameters"]), dtype=torch.float64)

    def reset(self, obs: np.ndarray, info: dict, seeds=None) -> None:
        self._generator = EpisodeStreams(self.episode_seeds(len(obs), seeds))
        self._warm = None

    def planning_game(self, warmup: bool):
        """The game ``plan`` solves (the scenario's; ``warmup``: this step follows the GT plan)."""
        return self.scenario.game

    def game_states(self, game, x: Tensor) -> Tensor:
        """The initial states of ``game`` from the joint state ``x``."""
        return x

    def robot_controls(self, game, sol) -> Tensor:
        """The robot's first controls ``(B, m)`` of a solution of ``game``."""
        return sol.controls[:, 0, self._rs]

    def plan(self, x: Tensor, theta: Tensor, on_failure: str | None = None, game=None) -> tuple[np.ndarray, np.ndarray]:
        """Robot controls ``(B, m)`` of ``game`` (default: ``planning_game``'s) with ``theta`` from
        ``x``, and the fallback mask."""
        game = self.planning_game(False) if game is None else game
        start = self.scenario.admissible_states(x, self.scenario.robot) if self.settings.start_state == "admissible" else x
        sol = solve(game, self.game_states(game, start), theta, warm_start=self._warm, options=self.solver_options)
        self.last_solution = sol
        self._warm = shift_warm_start(game, sol, steps=self.settings.warm_start_shift)
        return self._apply(x, self.robot_controls(game, sol), sol.converged, on_failure)

    def _apply(self, x: Tensor, u: Tensor, ok: Tensor, on_failure: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``u`` where the solve converged; elsewhere the robot's brake (``settings.robot_on_failure``),
        or with ``on_failure="unconverged_plan"`` the unconverged ``u`` where it is finite."""
        if self.settings.robot_on_failure == "max_deceleration":
            safe = self.scenario.max_deceleration_controls(x)[:, self._rs]
        else:
            safe = self.scenario.safe_controls(x)[:, self._rs]
        if on_failure == "unconverged_plan":
            safe = torch.where(torch.isfinite(u).all(-1, keepdim=True), u, safe)
        u = torch.where(ok[:, None], u, safe)
        return u.numpy().astype(np.float32), (~ok).numpy()

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        p = self.parse(obs)
        first_window = bool((p["valid"] < self.scenario.window).all())
        warmup = self.uses_gt_warmup and first_window
        theta = self.truth(info) if warmup else self.estimate(p, info)
        as_gt = warmup or self.follows_gt or (first_window and self.first_window_as_gt)
        u, fb = self.plan(p["state"], theta, self.settings.gt_on_failure if as_gt else None, self.planning_game(warmup))
        self.last_step = {"fallback": fb, "gt_warmup": np.full(len(fb), warmup)}
        return u

    @abc.abstractmethod
    def estimate(self, p: dict, info: dict) -> Tensor:
        """The parameters to plan with, in the layout of ``planning_game()``'s theta."""


class GroundTruth(GamePlanner):
    follows_gt = True
    oracle_use = "always"

    def estimate(self, p, info):
        return self.truth(info)


class _Bayesian(GamePlanner):
    """Planners that sample the VAE's belief."""

    def __init__(self, scenario, model=None, num_samples: int = 1000, num_clusters: int = 2, **kw):
        super().__init__(scenario, **kw)
        self.model = model if model is not None else self.pretrained()
        self.belief = Belief(self.model, num_samples)
        self.num_clusters = num_clusters
        self._belief: tuple[Tensor, Tensor] | None = None  # this step's (centres, weights)

    def samples(self, p: dict) -> Tensor:
        return self.belief.posterior_samples(p["window"], generator=self.generator, valid=p["valid"],
                                             before=p["before"], theta_known=self.known(p)).double()

    def clusters(self, p: dict):
        cl = kmeans(self.samples(p), self.num_clusters, generator=self.generator)
        # a canonical order (by the first hidden coordinate) keeps hypotheses aligned across steps
        order = cl.centers[..., 0].argsort(-1)
        centers = cl.centers.gather(1, order[..., None].expand_as(cl.centers))
        return centers, cl.weights.gather(1, order)


class BayesMAP(_Bayesian):
    def estimate(self, p, info):
        centers, weights = self.clusters(p)
        self._belief = (centers, weights)
        best = centers[torch.arange(len(centers)), weights.argmax(-1)]
        return self.scenario.with_hidden(self.known(p), best)

    def act(self, obs, info):
        u = super().act(obs, info)
        if not self.last_step["gt_warmup"].all():  # this step planned with the belief
            centers, weights = self._belief
            self.last_step.update(belief_centers=centers.numpy(), belief_weights=weights.numpy())
        return u


class BayesPinE(_Bayesian):
    """Planning in expectation over the clustered posterior (a multi-hypothesis game)."""

    uses_gt_warmup = False
    oracle_use = None  # the first window plans against the prior belief: no truth
    first_window_as_gt = True  # the first window plans against the prior belief
    branching_time: int | None = None  # None: the whole horizon

    def __init__(self, scenario, branching_time: int | None = None, **kw):
        super().__init__(scenario, **kw)
        if branching_time is not None:
            self.branching_time = branching_time
        self.mh = multi_hypothesis_game(scenario.game, scenario.robot, self.num_clusters, self.branching_time)

    def planning_game(self, warmup):
        return self.mh.game

    def game_states(self, game, x):
        return self.mh.initial_states(x)

    def robot_controls(self, game, sol):
        return self.mh.ego_controls(sol.controls)[:, 0]

    def estimate(self, p, info):
        centers, weights = self.clusters(p)
        self._belief = (centers, weights)
        K = self.num_clusters
        thetas = self.scenario.with_hidden(self.known(p)[:, None].expand(-1, K, -1), centers)
        return self.mh.pack_parameters(thetas, weights)

    def act(self, obs, info):
        u = super().act(obs, info)
        centers, weights = self._belief
        self.last_step.update(belief_centers=centers.numpy(), belief_weights=weights.numpy())
        return u


class BayesContingency(BayesPinE):
    branching_time = 5


class _MLE(GamePlanner):
    def __init__(self, scenario, model=None, prediction_horizon: int | None = None, **kw):
        super().__init__(scenario, **kw)
        self.model = model
        if prediction_horizon is None:
            prediction_horizon = self.settings.mle_prediction_horizon
        if prediction_horizon is None:  # the same observation model as the VAE's
            if model is None:
                try:
                    model = self.pretrained()
                except FileNotFoundError:
                    model = None
            prediction_horizon = model.config.prediction_horizon if model is not None else 0
        if self.settings.mle or self.settings.mle_solver:
            self.mle = MLEstimator(scenario, MLEConfig(**dict(self.settings.mle)), MLE_SOLVER.replace(**dict(self.settings.mle_solver)),
                                   prediction_horizon=prediction_horizon)
        else:
            self.mle = MLEstimator(scenario, prediction_horizon=prediction_horizon)
        self._own_window = self.mle.config.observe != "scenario"  # features the observation's window lacks
        self._est = None
        self._mle_warm = None
        self._history: list[Tensor] = []

    def reset(self, obs, info, seeds=None):
        super().reset(obs, info, seeds)
        self._est, self._mle_warm = None, None
        self._history = []

    def act(self, obs, info):
        if self._own_window:  # the joint states of the window and the one before it
            self._history = (self._history + [self.parse(obs)["state"]])[-(self.scenario.window + 1):]
        u = super().act(obs, info)
        if not self.last_step["gt_warmup"].all():  # this step planned with the MLE estimate
            self.last_step["estimates"] = self._est.numpy().copy()
        return u

    @abc.abstractmethod
    def initial_guess(self, B: int) -> Tensor:
        """The first estimates ``(B, h)``."""

    def estimate(self, p, info):
        known = self.known(p)
        if self._est is None:
            self._est = self.initial_guess(len(known))
        # the window moved by one step since the last call: so does the warm start (unless the settings reuse it as it is)
        warm = None if self._mle_warm is None else shift_warm_start(self.mle.game, self._mle_warm, steps=self.settings.warm_start_shift)
        window, before = p["window"], p["before"]
        if self._own_window:
            W = self.scenario.window
            if len(self._history) < W + 1:
                raise RuntimeError(f"the MLE observes {self.mle.config.observe}: it needs the states of the last {W + 1} "
                                   f"steps, seen {len(self._history)} (act on every step from reset)")
            states = torch.stack(self._history, 1)
            window, before = self.mle.observe(states[:, 1:]), states[:, 0]
        self._est, _, self._mle_warm, plan_known = self.mle.update(self._est, window, before, known, warm_start=warm,
                                                                   with_known=True)
        return self.scenario.with_hidden(plan_known, self._est)


class RandomMLE(_MLE):
    def initial_guess(self, B):
        return self.mle.uniform_guess(B, self.generator)


class PriorMLE(_MLE):
    def __init__(self, scenario, model=None, **kw):
        if model is None:
            settings = kw.get("settings")  # checked by GamePlanner
            model = (settings if isinstance(settings, PlannerSettings) else PlannerSettings()).pretrained(scenario)
        super().__init__(scenario, model=model, **kw)
        self.belief = Belief(model)

    def initial_guess(self, B):
        return self.belief.prior_samples(1, self.generator)[:, 0].double()


class StaticPrior(GamePlanner):
    def __init__(self, scenario, model=None, **kw):
        super().__init__(scenario, **kw)
        self.belief = Belief(model if model is not None else self.pretrained())
        self._sample = None

    def reset(self, obs, info, seeds=None):
        super().reset(obs, info, seeds)
        self._sample = None

    def samples_for(self, seeds) -> Tensor:
        """The prior samples ``(B, h)`` this agent plans with in episodes reset with ``seeds``:
        each drawn from its episode's stream alone, so a study's samples can be recomputed."""
        return self.belief.prior_samples(1, EpisodeStreams(self.episode_seeds(len(seeds), seeds)))[:, 0].double()

    def estimate(self, p, info):
        known = self.known(p)
        if self._sample is None:
            self._sample = self.belief.prior_samples(1, self.generator)[:, 0].double()
        return self.scenario.with_hidden(known, self._sample)

    def act(self, obs, info):
        u = super().act(obs, info)
        if not self.last_step["gt_warmup"].all():  # this step planned with the prior sample
            self.last_step["prior_sample"] = self._sample.numpy().copy()
        return u


PAPER_AGENTS = ("GT", "B-PinE", "B-MAP", "R-MLE", "BP-MLE", "St-BP")

register("GT", GroundTruth)
register("B-PinE", BayesPinE)
register("B-MAP", BayesMAP)
register("R-MLE", RandomMLE)
register("BP-MLE", PriorMLE)
register("St-BP", StaticPrior)
register("B-Cont", BayesContingency)
# the reference's observation model for the MLE baselines: the window predicted by the bare
# game (no prediction horizon beyond it), for ablations against the VAE's longer one
register("R-MLE-ref", lambda scenario, **kw: RandomMLE(scenario, prediction_horizon=0, **kw), oracle_use=RandomMLE.oracle_use)
register("BP-MLE-ref", lambda scenario, **kw: PriorMLE(scenario, prediction_horizon=0, **kw), oracle_use=PriorMLE.oracle_use)
