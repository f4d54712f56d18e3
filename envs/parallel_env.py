"""PettingZoo parallel environments over the batched core (one episode).

By default the robot is the only agent and the humans play the game internally, as in the
Gymnasium environment. With ``external_humans=True`` the humans become agents too (their
controls come from the caller, e.g. for multi-agent RL or custom human models) and nobody is
driven by the solver. Every agent gets the observation layout of ``observation.py`` (a human's ``known`` field holds
all parameters: the humans play the game of complete information) and the reward of its own
stage cost. Versioned names: ``intersection_v0``, ``highway_v0``,
``intersection4_v0`` (modules of the same names expose ``parallel_env`` and ``env``, made by
``version_module``). Episodes end for every agent together: terminated when the robot touches
another vehicle (``terminate_on_contact``, default on), else truncated at the scenario's
length; scenarios with a goal put the robot's ``is_success`` in every agent's final info.
``observation_noise`` (``envs/noise.py``): every agent observes the other players' observed
components with noise (the same draw for every observer), its own exactly.
"""
from __future__ import annotations

import warnings

import numpy as np
from bayes_inverse.solver import SolverOptions
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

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


class BayesInverseParallelEnv(EpisodeRendering, ParallelEnv):
    metadata = {"render_modes": ["human", "rgb_array"], "name": "bayes_inverse_v0", "is_parallelizable": True, "render_fps": 10}

    def __init__(self, scenario: str = "intersection", external_humans: bool = False, render_mode: str | None = None,
                 solver_options: SolverOptions | None = None, scenario_kwargs: dict | None = None,
                 renderer: str = "matplotlib", oracle: bool = False, terminate_on_contact: bool = True,
                 observation_noise=0.0):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.scenario = sc = make_scenario(scenario, **(scenario_kwargs or {}))
        check_renderer(sc, renderer)
        self.renderer = renderer
        self.oracle = bool(oracle)
        self.terminate_on_contact = bool(terminate_on_contact)
        self.metadata = dict(self.metadata, name=f"{sc.name}_v{sc.version}")
        external = tuple(range(sc.num_players)) if external_humans else (sc.robot,)
        self.possible_agents = [sc.player_names[p] for p in external]
        self._player = {sc.player_names[p]: p for p in external}
        self._spaces = {a: robot_spaces(sc, p, observation_noise) for a, p in self._player.items()}
        self.sim = BatchedSimulation(sc, 1, external=external, solver_options=solver_options,
                                     observation_noise=observation_noise)
        self.layout = ObservationLayout.of(sc)  # the robot's
        self._layouts = {a: ObservationLayout.of(sc, p) for a, p in self._player.items()}
        self.render_mode = render_mode
        self.agents: list[str] = []
        self._rng = None

    def observation_space(self, agent):
        return self._space(agent)[0]

    def action_space(self, agent):
        return self._space(agent)[1]

    def _space(self, agent):
        if agent not in self._spaces:
            raise ValueError(f"unknown agent {agent!r}; expected one of {sorted(self._spaces)}")
        return self._spaces[agent]

    def _observations(self):
        return {a: observe(self.sim, self._layouts[a], self._spaces[a][0])[0] for a in self.agents}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None or self._rng is None:
            self._rng, _ = seeding.np_random(seed)
        opts = reset_options(options, single=True, strict=False)
        check_reset_bounds(self.scenario, opts)
        if opts["unknown"]:  # PettingZoo's API test passes arbitrary options: ignore them, loudly
            warnings.warn(f"ignoring unknown reset options {opts['unknown']}; accepted: x0, theta, modes", stacklevel=2)
        self.sim.reset(self._rng, x0=opts["x0"], theta=opts["theta"], modes=opts["modes"])
        self.agents = list(self.possible_agents)
        info = episode_info(self.sim, 0, oracle=self.oracle)
        if self.render_mode == "human":
            self.render()
        return self._observations(), {a: dict(info) for a in self.agents}

    def step(self, actions: dict):
        if not self.agents:
            raise RuntimeError("the episode is over; call reset()")
        missing = set(self.agents) - set(actions)
        if missing:
            raise ValueError(f"step() needs an action for every live agent; missing {sorted(missing)}")
        controls = {}
        for a in self.agents:
            shape = self.action_space(a).shape
            act = as_real_array(actions[a], f"action of {a!r}", shape)
            if act.shape != shape:
                raise ValueError(f"action of {a!r} must have shape {shape}, got {act.shape}")
            controls[self._player[a]] = act[None]
        res = self.sim.step(controls)
        info = episode_info(self.sim, 0, res.solver_converged, res.solver_iterations, oracle=self.oracle)
        rewards = {a: float(res.rewards[0, self._player[a]]) for a in self.agents}
        terminated, truncated = (bool(v[0]) for v in episode_ends(self.sim, self.terminate_on_contact))
        if terminated or truncated:
            add_success(info, self.sim, 0)
        obs = self._observations()
        terminations = {a: terminated for a in self.agents}
        truncations = {a: truncated for a in self.agents}
        infos = {a: dict(info) for a in self.agents}
        if terminated or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The global state: the current joint state of all players."""
        return self.sim.state[0].cpu().numpy().astype(np.float64)


def aec_env(**kwargs):
    """The AEC version of ``BayesInverseParallelEnv(**kwargs)``."""
    return parallel_to_aec(BayesInverseParallelEnv(**kwargs))


def version_module(scenario: str):
    """``(parallel_env, env)`` entry points of one scenario, for its ``<name>_v<version>`` module."""

    def parallel_env(**kwargs) -> BayesInverseParallelEnv:
        return BayesInverseParallelEnv(scenario=scenario, **kwargs)

    def env(**kwargs):
        return aec_env(scenario=scenario, **kwargs)

    parallel_env.__doc__ = f"The PettingZoo parallel environment of the {scenario!r} scenario."
    env.__doc__ = f"The PettingZoo AEC environment of the {scenario!r} scenario."
    return parallel_env, env
