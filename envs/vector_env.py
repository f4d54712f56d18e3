"""The native batched Gymnasium environment: ``num_envs`` episodes in one simulation.

``gymnasium.make_vec("BayesInverse/Intersection-v0", num_envs=B,
vectorization_mode="vector_entry_point")`` returns this class: the humans of all B episodes
are driven by one batched game solve per step. Spaces, rewards and info keys are those of the
single-agent environment (``gym_env.py``), batched: observations ``(B, dim)``, actions
``(B, m)``, rewards/terminations/truncations ``(B,)`` and every info entry an array of length B
(with the ``_key`` masks Gymnasium vector environments use).

Each episode ends on its own: terminated on contact (``terminate_on_contact``, default on) or
truncated at the scenario's length, and restarts alone (``BatchedSimulation.reset_episodes``)
while the others go on. ``autoreset_mode`` is Gymnasium's (declared in ``metadata``):
``NEXT_STEP`` (default, Gymnasium's): the step after the one that ended an episode restarts
it, ignores its action and returns its first observation with zero reward and both flags
false; ``SAME_STEP``: the step that ends an episode restarts it at once and returns the new
episode's first observation, the last one in ``info["final_obs"]`` and its info in
``info["final_info"]`` (with the ``_final_obs`` / ``_final_info`` masks). ``is_success``
(scenarios with a goal) is in the info of the step that ends an episode (``final_info`` in
``SAME_STEP`` mode), masked by ``info["_is_success"]``. A restarted episode draws from the
batch's generator, or from its own generator where ``reset`` was given a list of seeds.

``scenario`` is a name (configured by ``scenario_kwargs``) or a configured ``Scenario``
(e.g. ``get_profile("original").scenario("intersection")``); ``human_on_failure`` and
``warm_start_shift`` go to the simulation (``core.BatchedSimulation``). ``oracle=True`` puts
each episode's truth in ``info["oracle"]`` (``shell.ORACLE_KEYS``); by default the info holds
diagnostics only. ``observation_noise`` makes the robot's observations of the humans noisy
(``envs/noise.py``): each episode's noise comes from its own stream, drawn at its (re)start
from the episode's generator.
"""
from __future__ import annotations

import numpy as np
from bayes_inverse.solver import SolverOptions
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .checks import as_real_array
from .core import BatchedSimulation
from .observation import ObservationLayout
from .scenarios import Scenario, make_scenario
from .scenarios.base import check_renderer
from .shell import check_reset_bounds, episode_ends, episode_info, episode_success, observe, reset_options, robot_spaces


class BayesInverseVectorEnv(VectorEnv):
    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, scenario: str | Scenario = "intersection", render_mode: str | None = None,
                 solver_options: SolverOptions | None = None, scenario_kwargs: dict | None = None,
                 device: str = "cpu", max_episode_steps: int | None = None, human_on_failure: str = "brake",
                 warm_start_shift: int = 1, renderer: str = "matplotlib", oracle: bool = False,
                 terminate_on_contact: bool = True, autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
                 observation_noise=0.0):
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
        self.terminate_on_contact = bool(terminate_on_contact)
        modes = (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP)
        mode = AutoresetMode(autoreset_mode) if isinstance(autoreset_mode, str) else autoreset_mode
        if mode not in modes:
            raise ValueError(f"autoreset_mode must be one of {[m.value for m in modes]}, got {autoreset_mode!r}")
        self.autoreset_mode = mode
        self.metadata = dict(self.metadata, autoreset_mode=mode)
        if max_episode_steps is not None and max_episode_steps != self.scenario.episode_steps:
            raise ValueError(f"episodes of {self.scenario.name!r} have {self.scenario.episode_steps} steps; got max_episode_steps={max_episode_steps}")
        self.num_envs = num_envs
        self.sim = BatchedSimulation(self.scenario, num_envs, solver_options=solver_options, device=device,
                                     human_on_failure=human_on_failure, warm_start_shift=warm_start_shift,
                                     observation_noise=observation_noise)
        self.layout = ObservationLayout.of(self.scenario)
        self.single_observation_space, self.single_action_space = robot_spaces(self.scenario, observation_noise=observation_noise)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = render_mode
        self._needs_reset = np.zeros(num_envs, dtype=bool)
        self._renderer = None
        self._episode_rngs: list[np.random.Generator] | None = None  #: per-episode generators (seeded by a list)

    def _obs(self) -> np.ndarray:
        return observe(self.sim, self.layout, self.single_observation_space)

    def _infos(self, converged=None, iterations=None, ended=None) -> dict:
        per = [episode_info(self.sim, i, converged, iterations, oracle=self.oracle) for i in range(self.num_envs)]
        out = _batched(per, self.num_envs)
        success = episode_success(self.sim) if ended is not None and ended.any() else None
        if success is not None:
            out["is_success"], out["_is_success"] = success & ended, ended.copy()
        return out

    def _restart(self, episodes: np.ndarray) -> None:
        """Restart ``episodes`` alone, each from its own generator if ``reset`` was given seeds."""
        idx = np.flatnonzero(episodes)
        rng = self.np_random if self._episode_rngs is None else [self._episode_rngs[i] for i in idx]
        self.sim.reset_episodes(idx, rng)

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
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        return self._obs(), self._infos()

    def step(self, actions):
        a = as_real_array(actions, "actions", self.action_space.shape)
        if a.shape != self.action_space.shape:
            raise ValueError(f"actions must have shape {self.action_space.shape}, got {a.shape}")
        restarted = self._needs_reset
        if restarted.any():  # NEXT_STEP: the episodes that ended last step start again, and wait
            self._restart(restarted)
        res = self.sim.step({self.scenario.robot: a}, active=None if not restarted.any() else ~restarted)
        rewards = res.rewards[:, self.scenario.robot].cpu().numpy()
        terminated, truncated = episode_ends(self.sim, self.terminate_on_contact)
        terminated, truncated = terminated & ~restarted, truncated & ~restarted
        ended = terminated | truncated
        infos = self._infos(res.solver_converged, res.solver_iterations, ended)
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._needs_reset = ended
            return self._obs(), rewards, terminated, truncated, infos
        obs = self._obs()
        if ended.any():  # SAME_STEP: restart now; the last observation and info go in final_obs / final_info
            final_obs = np.empty(self.num_envs, dtype=object)
            for i in np.flatnonzero(ended):
                final_obs[i] = obs[i].copy()
            self._restart(ended)
            obs = self._obs()
            infos = dict(self._infos(), final_obs=final_obs, _final_obs=ended.copy(), final_info=infos,
                         _final_info=ended.copy())
        return obs, rewards, terminated, truncated, infos

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = self.scenario.make_renderer(self.renderer)
        return tuple(self._renderer.draw(self.sim.states[i, : int(self.sim.times[i]) + 1].cpu().numpy(), self.sim.theta[i].cpu().numpy())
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
