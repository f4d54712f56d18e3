"""Registry of robot agents: ``register(name, factory)``, ``make(name, scenario, **kwargs)``,
``available()``. A factory is any callable ``factory(scenario, **kwargs) -> Agent``; a plain
per-instance policy can be registered with ``register_policy(name, policy)``."""
from __future__ import annotations

from collections.abc import Callable

from .base import Agent, CallableAgent

_REGISTRY: dict[str, Callable[..., Agent]] = {}


def register(name: str, factory: Callable[..., Agent], overwrite: bool = False) -> None:
    if not isinstance(name, str) or not name:
        raise ValueError(f"agent name must be a non-empty string, got {name!r}")
    if not callable(factory):
        raise ValueError(f"factory of agent {name!r} must be callable, got {type(factory).__name__}")
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"an agent named {name!r} is registered already (pass overwrite=True to replace it)")
    _REGISTRY[name] = factory


def register_policy(name: str, policy: Callable, pass_info: bool = False, overwrite: bool = False) -> None:
    """Register a per-instance policy ``policy(obs_row) -> action`` as agent ``name``."""
    register(name, lambda scenario, **kw: CallableAgent(scenario, policy, pass_info=pass_info, name=name), overwrite)


def make(name: str, scenario, **kwargs) -> Agent:
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown agent {name!r}; registered agents: {available()}") from None
    agent = factory(scenario, **kwargs)
    if not isinstance(agent, Agent):
        raise ValueError(f"factory of agent {name!r} returned {type(agent).__name__}, not an Agent")
    agent.name = name
    return agent


def available() -> list[str]:
    return sorted(_REGISTRY)


def unregister(name: str) -> None:
    _REGISTRY.pop(name, None)
