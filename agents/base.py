"""The agent protocol: a batched robot policy over the vector environment.

An agent acts on a batch of observations ``(B, D)`` (the layout of ``envs/observation.py``)
and returns a batch of robot controls ``(B, m)``. ``reset(obs, info, seeds=None)`` starts B new
episodes; ``seeds`` gives each episode its own random seed, so that an episode's randomness
(posterior samples, initial guesses) is the same whichever batch it runs in (the evaluation
harness passes one per trial); without it episode ``i`` gets ``episode_seed(agent seed, i)``.
``act(obs, info)`` is called once per step. Everything a policy may use is in the observation
(the exact current state, the inference window, the robot's own known parameters; named
fields via ``ObservationLayout.get``). ``info`` is the vector environment's info dict of
diagnostics; the truth is in it only where the environment was made with ``oracle=True``
(``info["oracle"]``), and an agent that reads it says so in ``oracle_use``: ``"always"`` (GT),
``"first window"`` (the planners' GT warm-up of the first window, which the reference
prescribes, ``GamePlanner.uses_gt_warmup``) or ``None`` (the default: the agent never reads
it). The evaluation harness makes the environment with the oracle channel only for agents
that declare it, and the study's tables mark them.

After every ``act`` an agent exposes ``last_step``: a dict of per-episode arrays, at least
``fallback (B,)`` (the agent's own planning failed and it applied the safe control: brake,
no steering); evaluation records it, and keeps the trajectories of the optional
``belief_centers (B, K, h)``, ``belief_weights (B, K)`` (Bayesian planners, on the steps that used them) and
``estimates (B, h)`` (MLE planners, on the steps that used them) for the figures.

``CallableAgent`` turns any per-instance policy ``f(obs_row) -> action`` into an agent (the
call is made once per episode of the batch: a user's policy is opaque, so it cannot be
batched for them).
"""
from __future__ import annotations

import abc
from collections.abc import Callable

import numpy as np

from bayes_inverse.seeding import episode_seed


class Agent(abc.ABC):
    """Base class of batched robot agents."""

    #: registry name, set by ``register``
    name: str = "agent"
    #: when the agent reads the truth in ``info["oracle"]``: ``"always"``, ``"first window"`` or
    #: ``None`` (never; the environment then need not carry it)
    oracle_use: str | None = None

    def __init__(self, scenario):
        self.scenario = scenario
        self.last_step: dict = {}

    #: the agent's seed (``make(name, scenario, seed=...)``); per-episode seeds derive from it
    seed: int = 0

    def reset(self, obs: np.ndarray, info: dict, seeds=None) -> None:  # noqa: B027 - an optional hook
        """Start ``len(obs)`` new episodes (``seeds``: one per episode, see the module docstring)."""

    def episode_seeds(self, batch: int, seeds=None) -> list[int]:
        """``seeds`` checked against the batch, or the defaults ``episode_seed(self.seed, i)``."""
        if seeds is None:
            return [episode_seed(self.seed, i) for i in range(batch)]
        seeds = [int(s) for s in np.asarray(seeds).reshape(-1)]
        if len(seeds) != batch:
            raise ValueError(f"reset needs one seed per episode ({batch}), got {len(seeds)}")
        return seeds

    @abc.abstractmethod
    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        """Robot actions ``(B, m)`` for the observations ``obs`` of ``B`` episodes."""

    def action_dim(self) -> int:
        return self.scenario.game.dynamics.subsystems[self.scenario.robot].control_dim


class CallableAgent(Agent):
    """A per-instance policy ``policy(obs_row (D,)) -> action (m,)`` (optionally
    ``policy(obs_row, info_row)`` with ``pass_info=True``) as a batched agent."""

    def __init__(self, scenario, policy: Callable, pass_info: bool = False, name: str = "callable"):
        super().__init__(scenario)
        if not callable(policy):
            raise ValueError(f"policy must be callable, got {type(policy).__name__}")
        self.policy, self.pass_info, self.name = policy, pass_info, name

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        B, m = len(obs), self.action_dim()
        out = np.zeros((B, m), dtype=np.float32)
        for i in range(B):
            row = _info_row(info, i) if self.pass_info else None
            a = self.policy(obs[i], row) if self.pass_info else self.policy(obs[i])
            a = np.asarray(a, dtype=np.float32).reshape(-1)
            if a.shape != (m,):
                raise ValueError(f"policy {self.name!r} returned an action of shape {a.shape}, expected ({m},)")
            out[i] = a
        self.last_step = {"fallback": np.zeros(B, dtype=bool)}
        return out


def _info_row(info: dict, i: int) -> dict:
    """Episode ``i``'s entries of a vector environment's info (nested dicts likewise, the ``_key`` masks left out)."""
    return {k: _info_row(v, i) if isinstance(v, dict) else v[i] for k, v in info.items() if not k.startswith("_")}
