"""stable-baselines3 on the native batched vector environment.

``SB3VecEnv(num_envs, scenario)`` is a stable-baselines3 ``VecEnv`` over
``BayesInverseVectorEnv``: one call steps all its episodes with one batched game solve of the
humans (not one process or one solve per episode). Actions are normalized to ``[-1, 1]`` and
mapped onto the robot's control bounds (SB3's Gaussian policies would otherwise saturate the
intersection's +-0.12 bounds); observations are the environment's (``envs/observation.py``)
as float32. Each episode ends on its own (terminated on contact, truncated at the scenario's
length) and restarts alone, as SB3 expects: the returned observation is then the next
episode's first, the last one is in ``infos[i]["terminal_observation"]``,
``infos[i]["TimeLimit.truncated"]`` says whether it was truncated rather than terminated, and
``infos[i]["is_success"]`` is there for scenarios with a goal. Needs the ``rl`` extra (``pip install -e ".[rl]"``); ``recipes/train_ppo.py`` trains
PPO with it.
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces

try:
    from stable_baselines3.common.vec_env import VecEnv
except ImportError as e:  # pragma: no cover - depends on the installation
    raise ImportError("the stable-baselines3 adapter needs stable-baselines3: pip install 'bayes-inverse-games[rl]'") from e

from .vector_env import BayesInverseVectorEnv


class SB3VecEnv(VecEnv):
    """A stable-baselines3 ``VecEnv`` of ``num_envs`` episodes of ``scenario`` (see the module docstring)."""

    def __init__(self, num_envs: int, scenario: str = "intersection", seed: int = 0, **env_kwargs):
        self.env = BayesInverseVectorEnv(num_envs=num_envs, scenario=scenario, autoreset_mode="SameStep", **env_kwargs)
        self.scenario = self.env.scenario
        single = self.env.single_observation_space
        obs_space = spaces.Box(-np.inf, np.inf, shape=single.shape, dtype=np.float32)
        low, high = self.env.single_action_space.low, self.env.single_action_space.high
        self._low, self._high = low.astype(np.float64), high.astype(np.float64)
        super().__init__(num_envs, obs_space, spaces.Box(-1.0, 1.0, shape=low.shape, dtype=np.float32))
        self._seed: int | None = seed
        self._actions: np.ndarray | None = None

    def controls(self, actions: np.ndarray) -> np.ndarray:
        """Robot controls of normalized actions ``(B, m)`` in ``[-1, 1]`` (clipped)."""
        a = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        return self._low + 0.5 * (a + 1.0) * (self._high - self._low)

    def reset(self) -> np.ndarray:
        obs, _ = self.env.reset(seed=self._seed)
        self._seed = None  # later resets continue the seeded generator
        return obs.astype(np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs, -1)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        obs, rewards, terminated, truncated, info = self.env.step(self.controls(self._actions))
        self._actions = None
        dones = terminated | truncated
        infos = [{} for _ in range(self.num_envs)]
        if dones.any():  # the env restarted these episodes in this step (SAME_STEP)
            final = info["final_info"]
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = np.asarray(info["final_obs"][i], dtype=np.float32)
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
                if "is_success" in final:
                    infos[i]["is_success"] = bool(final["is_success"][i])
        return obs.astype(np.float32), rewards.astype(np.float32), dones, infos

    def seed(self, seed: int | None = None):
        self._seed = seed
        return [seed] * self.num_envs

    def close(self) -> None:
        self.env.close()

    # SB3's attribute plumbing: one environment object holds every episode
    def get_attr(self, attr_name, indices=None):
        return [getattr(self.env, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self.env, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        return [getattr(self.env, method_name)(*method_args, **method_kwargs)] * len(self._indices(indices))

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._indices(indices))

    def _indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else list(indices)
