"""The native batched Gymnasium environment: ``num_envs`` episodes in one simulation.

``gymnasium.make_vec("BayesInverse/Intersection-v0", num_envs=B,
vectorization_mode="vector_entry_point")`` returns this class: the humans of all B episodes
are driven by one batched game solve per step. Spaces, rewards and info keys are those of the
single-agent environment (``gym_env.py``), batched: observations ``(B, dim)``, actions
``(B, m)``, rewards/terminations/truncations ``(B,)`` and every info entry an array of length B
(with the ``_key`` masks Gymnasium vector environments use).

All episodes have the same length, so they end together. Autoreset follows Gymnasium's
default ``NEXT_STEP`` mode: the step after the one that truncated resets every episode,
ignores the actions and returns the first observations with zero rewards.

``scenario`` is a name (configured by ``scenario_kwargs``) or a configured ``Scenario``
(e.g. ``get_profile("original").scenario("intersection")``); ``human_on_failure`` and
``warm_start_shift`` go to the simulation (``core.BatchedSimulation``). ``oracle=True`` puts
each episode's truth in ``info["oracle"]`` (``shell.ORACLE_KEYS``); by default the info holds
diagnostics only.
"""
from __future__ import annotations

import numpy as np
from bayes_inverse.solver import SolverOptions
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .core import BatchedSimulation, as_real_array
from .observation import ObservationLayout
from .scenarios import Scenario, make_scenario
from .scenarios.base import check_renderer
from .shell import check_reset_bounds, episode_info, reset_options, robot_spaces


class BayesInverseVectorEnv(VectorEnv):
    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, scenario: str | Scenario = "intersection", render_mode: str | None = None,
                 solver_options: SolverOptions | None = None, scenario_kwargs: dict | None = None,
                 device: str = "cpu", max_episode_steps: int | None = None, human_on_failure: str = "brake",
                 warm_start_shift: int = 1, renderer: str = "matplotlib", oracle: bool = False):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"the vector environment renders 'rgb_array' only, got {render_mode!r}")
        if isinstance(scenario, Scenario):  # a configured scenario (e.g. an evaluation profile's)
            if scenario_kwargs:
                raise ValueError("scenario_kwargs configure a scenario given by name; this one is configured already")
            self.scenario = scenario
        else:
            self.scenario = make_scenario(scenario, **(scenario_kwargs or {}))
        check_renderer(self.scenario, renderer)
        self.renderer = renderer
        self.oracle = bool(oracle)
        if max_episode_steps is not None and max_episode_steps != self.scenario.episode_steps:
            raise ValueError(f"episodes of {self.scenario.name!r} have {self.scenario.episode_steps} steps; got max_episode_steps={max_episode_steps}")
        self.num_envs = num_envs
        self.sim = BatchedSimulation(self.scenario, num_envs, solver_options=solver_options, device=device,
                                     human_on_failure=human_on_failure, warm_start_shift=warm_start_shift)
        self.layout = ObservationLayout.of(self.scenario)
        self.single_observation_space, self.single_action_space = robot_spaces(self.scenario)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = render_mode
        self._needs_reset = False
        self._renderer = None
        self._episode_rngs: list[np.random.Generator] | None = None  #: per-episode generators (seeded by a list)

    def _obs(self) -> np.ndarray:
        feats, before, valid = self.sim.window()
        return self.layout.build(self.sim.state, feats, before, valid, self.sim.theta)

    def _infos(self, converged=None, iterations=None) -> dict:
        per = [episode_info(self.sim, i, converged, iterations, oracle=self.oracle) for i in range(self.num_envs)]
        return _batched(per, self.num_envs)

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        """Start ``num_envs`` new episodes. ``seed``: an int seeds the batch's one generator (all
        episodes drawn from it together, as before); a list of ``num_envs`` seeds (ints or
        ``None``) gives each episode a generator of its own, so that episode ``i`` is the one a
        single environment reset with ``seeds[i]`` starts (as with ``gymnasium.vector.SyncVectorEnv``),
        and later resets without a seed go on drawing each episode from its own generator."""
        opts = reset_options(options, single=False)
        check_reset_bounds(self.scenario, opts)
        if isinstance(seed, (list, tuple)):
            if len(seed) != self.num_envs or not all(s is None or (isinstance(s, (int, np.integer)) and not isinstance(s, bool))
                                                      for s in seed):
                raise ValueError(f"seed must be an int or a list of {self.num_envs} ints or None (one per episode), "
                                 f"got {seed!r}")
            super().reset(seed=None)
            self._episode_rngs = [seeding.np_random(None if s is None else int(s))[0] for s in seed]
        else:
            super().reset(seed=seed)
            if seed is not None:
                self._episode_rngs = None
        rng = self.np_random if self._episode_rngs is None else self._episode_rngs
        self.sim.reset(rng, x0=opts["x0"], theta=opts["theta"], modes=opts["modes"])
        self._needs_reset = False
        return self._obs(), self._infos()

    def step(self, actions):
        B = self.num_envs
        if self._needs_reset:
            obs, infos = self.reset()
            zeros = np.zeros(B)
            return obs, zeros, np.zeros(B, dtype=bool), np.zeros(B, dtype=bool), infos
        a = as_real_array(actions, "actions", self.action_space.shape)
        if a.shape != self.action_space.shape:
            raise ValueError(f"actions must have shape {self.action_space.shape}, got {a.shape}")
        res = self.sim.step({self.scenario.robot: a})
        rewards = res.rewards[:, self.scenario.robot].cpu().numpy()
        truncated = np.full(B, bool(res.truncated))
        self._needs_reset = bool(res.truncated)
        return self._obs(), rewards, np.zeros(B, dtype=bool), truncated, self._infos(res.solver_converged, res.solver_iterations)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = self.scenario.make_renderer(self.renderer)
        return tuple(self._renderer.draw(self.sim.states[i, : self.sim.t + 1].cpu().numpy(), self.sim.theta[i].cpu().numpy())
                     for i in range(self.num_envs))

    def close_extras(self, **kwargs):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _batched(per: list[dict], n: int) -> dict:
    """Per-episode info dicts as one dict of arrays of length ``n`` with Gymnasium's ``_key``
    masks (nested dicts, the oracle channel's, likewise)."""
    out = {}
    for k in per[0]:
        if isinstance(per[0][k], dict):
            out[k] = _batched([p[k] for p in per], n)
        else:
            out[k] = np.stack([np.asarray(p[k]) for p in per])
        out["_" + k] = np.ones(n, dtype=bool)
    return out
