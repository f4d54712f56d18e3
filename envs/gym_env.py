"""Gymnasium single-agent environments: the robot drives, the humans play games.

Registered on ``import bayes_inverse`` as ``BayesInverse/Intersection-v0``,
``BayesInverse/Highway-v0`` and ``BayesInverse/Intersection4-v0``; each also has a
``vector_entry_point`` to the native batched environment (``vector_env.py``).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from bayes_inverse.solver import SolverOptions

from .checks import as_real_array
from .core import BatchedSimulation
from .observation import ObservationLayout
from .scenarios import make_scenario
from .scenarios.base import check_renderer
from .shell import (
    EpisodeRendering,
    add_success,
    check_reset_bounds,
    episode_ends,
    episode_info,
    observe,
    reset_options,
    robot_spaces,
)


class BayesInverseEnv(EpisodeRendering, gym.Env):
    """A robot among game-playing humans (single agent: the robot).

    ## Description
    The humans act by model-predictive game play with their true (hidden) parameters: every
    step they solve the scenario's game from the current state and apply the first control.
    The robot is the agent. Scenarios: ``"intersection"`` (2-player, the paper's experiment),
    ``"highway"`` (1-D, the human's desired speed is hidden) and ``"intersection4"`` (robot
    and three humans).

    ## Action Space
    ``Box`` of the robot's controls within its bounds (bicycle: acceleration, steering angle;
    highway: acceleration). Actions outside the bounds are clipped (counted in
    ``info["clipped_actions"]``); a wrong shape, NaN/inf or a dtype other than a real number
    (integer or float; bool, complex, strings and objects are refused) raises ``ValueError``.

    ## Observation Space
    ``Box(float64)`` laid out as in ``ObservationLayout`` (``observation.py``): current joint
    state (exact), the window of observed features inference uses, the joint state before the
    window, the number of valid window steps and the parameters the robot knows (its own goal or
    reference speed: everything its reward depends on). ``env.unwrapped.layout.split(obs)``
    unpacks it; ``layout.get(obs, "robot.v")`` / ``layout.get(obs, "robot.goal")`` read named
    fields. Policies read the observation; ``info`` is for diagnostics.

    ## Rewards
    Minus the robot's stage cost of the step (goal or speed tracking, control effort, collision
    hinge), evaluated with the robot's true parameters.

    ## Starting State
    The scenario's initial-state and parameter distributions; ``reset(options=...)`` accepts
    ``x0``, ``theta`` and ``modes`` to fix them: ``modes`` (an integer label, index into
    ``scenario.mode_names``) fixes the prior mode the parameters are drawn from, and ``theta``
    given without ``modes`` is labelled with the mode the scenario assigns to it
    (``scenario.mode_of``), so ``info["mode"]`` always describes the parameters.

    ## Episode End
    Terminated when the robot touches another vehicle (``scenario.contact``: the scenario's
    ``contact_definition``) unless the environment was made with ``terminate_on_contact=False``;
    truncated after the scenario's ``episode_steps`` (75 for the intersections, 40 for the
    highway and the merge; also the registered spec's ``max_episode_steps``). At the episode's
    end, scenarios with a goal (the intersections) put ``is_success`` in ``info``: the robot
    within ``goal_tolerance`` of its goal, with no step in contact. Stepping an ended episode
    raises ``RuntimeError``.

    ## Info
    Diagnostics that reveal no hidden parameter: ``t``, ``known_parameters`` (the observation's
    ``known`` field as a full parameter vector, the hidden entries zeroed), ``contact`` (the robot
    touches another vehicle now), ``contact_steps`` (steps in contact so far), ``min_distance``
    (robot to the nearest other vehicle, over the episode so far), ``min_pair_distance``,
    ``human_solver_converged``, ``human_solver_iterations``, ``human_fallbacks`` (steps on which
    the humans' solve failed and they braked), ``clipped_actions``. The truth only with
    ``oracle=True``, under ``info["oracle"]``: ``true_parameters``, ``hidden_parameters``,
    ``mode``, ``mode_name`` (for an oracle agent such as GT, or the reference's first-window GT
    warm-up; a policy that learns from it learns what no robot can observe).

    ## Arguments
    ``scenario`` (name), ``oracle`` (put the truth in ``info["oracle"]``; default off),
    ``terminate_on_contact`` (default on), ``observation_noise`` (the robot's observation noise:
    a standard deviation per observed feature, or one for all, in the scenario's units; default
    0; ``envs/noise.py``),
    ``render_mode`` (``"human"`` or ``"rgb_array"``),
    ``solver_options`` (``SolverOptions`` of the humans' solves), ``scenario_kwargs``,
    ``renderer`` (one of the scenario's ``renderers``: ``"matplotlib"``, and for the highway
    ``"highway-env"``, its own graphics).

    ## Version History
    v0: initial release.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(self, scenario: str = "intersection", render_mode: str | None = None,
                 solver_options: SolverOptions | None = None, scenario_kwargs: dict | None = None,
                 renderer: str = "matplotlib", oracle: bool = False, terminate_on_contact: bool = True,
                 observation_noise=0.0):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.scenario = make_scenario(scenario, **(scenario_kwargs or {}))
        check_renderer(self.scenario, renderer)
        self.renderer = renderer
        self.oracle = bool(oracle)
        self.terminate_on_contact = bool(terminate_on_contact)
        self._over = True
        self.sim = BatchedSimulation(self.scenario, 1, solver_options=solver_options, observation_noise=observation_noise)
        self.layout = ObservationLayout.of(self.scenario)
        self.observation_space, self.action_space = robot_spaces(self.scenario, observation_noise=observation_noise)
        self.render_mode = render_mode

    def _obs(self) -> np.ndarray:
        return observe(self.sim, self.layout, self.observation_space)[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        opts = reset_options(options, single=True)
        check_reset_bounds(self.scenario, opts)
        self.sim.reset(self.np_random, x0=opts["x0"], theta=opts["theta"], modes=opts["modes"])
        self._over = False
        if self._renderer is not None:
            self._renderer.clear()
        if self.render_mode == "human":
            self.render()
        return self._obs(), episode_info(self.sim, 0, oracle=self.oracle)

    def step(self, action):
        if self._over:
            raise RuntimeError("the episode is over (or was never started); call reset()")
        a = as_real_array(action, "action", self.action_space.shape)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {a.shape}")
        res = self.sim.step({self.scenario.robot: a[None]})
        reward = float(res.rewards[0, self.scenario.robot])
        info = episode_info(self.sim, 0, res.solver_converged, res.solver_iterations, oracle=self.oracle)
        terminated, truncated = (bool(v[0]) for v in episode_ends(self.sim, self.terminate_on_contact))
        if terminated or truncated:
            self._over = True
            add_success(info, self.sim, 0)
        if self.render_mode == "human":
            self.render()
        return self._obs(), reward, terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
        return super().render()
