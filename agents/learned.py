"""Learned robot policies: an agent from a trained policy network (the shipped PPO baseline).

``LearnedPolicy`` is a batched agent around an MLP policy: observations are normalized with
the running statistics that training kept (``VecNormalize``), clipped, passed through the
network, and its deterministic action (the Gaussian's mean, clipped to ``[-1, 1]``) is mapped
onto the robot's control bounds. It needs torch only; stable-baselines3 is needed to *train*
one (``recipes/train_ppo.py``, the ``rl`` extra), not to use it.

A policy file is plain data: ``<name>.pt`` holds the network's tensors (read with
``torch.load(weights_only=True)``: loading never runs code from it) and ``<name>.json`` the
architecture, the normalization statistics, the scenario's ``config()``, the observation
layout and the ``sha256`` of the ``.pt``; a mismatch of any of them is refused with a
``ValueError``. Shipped policies lie in ``agents/policies/`` (``ppo_<scenario>``); ``make("PPO",
scenario)`` loads the one of ``scenario``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.inference.checkpoints import file_sha256

from .base import Agent

FORMAT_VERSION = 1
POLICIES = Path(__file__).parent / "policies"


class MLPPolicy(torch.nn.Module):
    """The actor of stable-baselines3's ``MlpPolicy``: ``tanh`` layers, then a linear action head."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: tuple[int, ...] = (64, 64)):
        super().__init__()
        layers, d = [], obs_dim
        for h in hidden:
            layers += [torch.nn.Linear(d, h), torch.nn.Tanh()]
            d = h
        self.body = torch.nn.Sequential(*layers)
        self.action = torch.nn.Linear(d, action_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.action(self.body(obs))


def observation_signature(scenario) -> dict:
    from bayes_inverse.envs.observation import ObservationLayout

    layout = ObservationLayout.of(scenario)
    return {"dim": layout.dim, "names": list(layout.names)}


def save_policy(path: str | Path, net: MLPPolicy, scenario, obs_mean, obs_var, *, clip_obs: float, hidden,
                extra: dict | None = None) -> Path:
    """Write ``path.pt`` (tensors) and ``path.json`` (everything else); returns the ``.pt`` path."""
    path = Path(path).with_suffix(".pt")
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({k: v.detach().cpu().float() for k, v in net.state_dict().items()}, path)
    meta = {
        "format_version": FORMAT_VERSION,
        "hidden": list(hidden),
        "clip_obs": float(clip_obs),
        "obs_mean": [float(v) for v in np.asarray(obs_mean).reshape(-1)],
        "obs_var": [float(v) for v in np.asarray(obs_var).reshape(-1)],
        "scenario": scenario.config(),
        "observation": observation_signature(scenario),
        "sha256": file_sha256(path),
        **(extra or {}),
    }
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2))
    return path


def load_policy(path: str | Path, scenario) -> tuple[MLPPolicy, dict]:
    """The network and metadata of policy file ``path`` (``.pt``, its ``.json`` beside it) for ``scenario``."""
    path = Path(path).with_suffix(".pt")
    if not path.exists():
        shipped = sorted(p.stem for p in POLICIES.glob("*.pt"))
        raise FileNotFoundError(f"no policy file {path}; shipped policies: {shipped}")
    meta = json.loads(path.with_suffix(".json").read_text())
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: policy format {meta.get('format_version')!r}, expected {FORMAT_VERSION}")
    if meta.get("sha256") != file_sha256(path):
        raise ValueError(f"{path}: its sha256 differs from the one recorded in {path.with_suffix('.json').name}")
    scenario.check_config(meta["scenario"], what=f"policy {path.name}")
    if meta["observation"] != observation_signature(scenario):
        raise ValueError(f"policy {path.name} was trained on another observation layout than {scenario.name!r} has now")
    state = torch.load(path, map_location="cpu", weights_only=True)
    obs_dim = meta["observation"]["dim"]
    net = MLPPolicy(obs_dim, state["action.weight"].shape[0], tuple(meta["hidden"]))
    net.load_state_dict(state)
    net.eval()
    return net, meta


class LearnedPolicy(Agent):
    """A trained policy network as a batched agent (deterministic actions); see the module docstring."""

    def __init__(self, scenario, path: str | Path | None = None, seed: int = 0, settings=None):
        """``settings`` (the planners' ``PlannerSettings``, passed by the harness under a profile) changes nothing: a trained
        policy has no planner settings."""
        super().__init__(scenario)
        self.seed = seed
        self.path = Path(path) if path is not None else POLICIES / f"ppo_{scenario.name}"
        self.net, self.meta = load_policy(self.path, scenario)
        self._mean = torch.tensor(self.meta["obs_mean"], dtype=torch.float32)
        self._std = torch.tensor(self.meta["obs_var"], dtype=torch.float32).add(1e-8).sqrt()
        dyn = scenario.game.dynamics.subsystems[scenario.robot]
        self._low = torch.tensor(dyn.control_lower, dtype=torch.float32)
        self._high = torch.tensor(dyn.control_upper, dtype=torch.float32)

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        x = ((x - self._mean) / self._std).clamp(-self.meta["clip_obs"], self.meta["clip_obs"])
        with torch.no_grad():
            a = self.net(x).clamp(-1.0, 1.0)
        u = self._low + 0.5 * (a + 1.0) * (self._high - self._low)
        self.last_step = {"fallback": np.zeros(len(x), dtype=bool)}
        return u.numpy().astype(np.float32)


def _register() -> None:
    from .registry import register

    register("PPO", lambda scenario, **kw: LearnedPolicy(scenario, **kw))


_POLICY_FILES: dict[str, Path] = {}  #: agent name -> policy file registered by register_policy_file


def register_policy_file(name: str, path: str | Path) -> None:
    """Register the policy file ``path`` (``.pt`` with its ``.json``, as ``recipes/train_ppo.py``
    writes) as agent ``name`` (``evaluate.py --policy NAME=PATH``): a ``LearnedPolicy`` of that
    file, for the scenario it was trained on. Registering the same name and file again is a
    no-op; another file under a registered name, or a name the registry holds already, is a
    ``ValueError``. The file is read when an agent is made (``make``), not here."""
    from .registry import available, register

    path = Path(path).with_suffix(".pt").resolve()
    if _POLICY_FILES.get(name) == path:
        return
    if name in _POLICY_FILES or name in available():
        raise ValueError(f"an agent named {name!r} is registered already; give the policy file {path} another name")
    if not path.is_file() or not path.with_suffix(".json").is_file():
        raise ValueError(f"policy {name!r}: no policy file {path} with its {path.with_suffix('.json').name} beside it")
    register(name, lambda scenario, **kw: LearnedPolicy(scenario, path=path, **kw))
    _POLICY_FILES[name] = path


_register()
