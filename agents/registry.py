"""Registry of robot agents: ``register(name, factory)``, ``make(name, scenario, **kwargs)``,
``available()``. A factory is any callable ``factory(scenario, **kwargs) -> Agent``; a plain
per-instance policy can be registered with ``register_policy(name, policy)`` (or
``register_policy(name, make=lambda scenario: policy)`` for one that depends on the scenario). Each name also
records when its agent reads the oracle channel (``oracle_use(name)``; ``Agent.oracle_use``)."""
from __future__ import annotations

from collections.abc import Callable

from .base import Agent, CallableAgent

_REGISTRY: dict[str, Callable[..., Agent]] = {}
_ORACLE_USE: dict[str, str | None] = {}
ORACLE_USES = (None, "first window", "always")
_FROM_FACTORY = object()


def register(name: str, factory: Callable[..., Agent], overwrite: bool = False, oracle_use=_FROM_FACTORY) -> None:
    """Register ``factory`` as agent ``name``. ``oracle_use``: when its agents read the truth
    (``Agent.oracle_use``); by default the factory's own ``oracle_use`` (an ``Agent`` class's),
    else ``None``."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"agent name must be a non-empty string, got {name!r}")
    if not callable(factory):
        raise ValueError(f"factory of agent {name!r} must be callable, got {type(factory).__name__}")
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"an agent named {name!r} is registered already (pass overwrite=True to replace it)")
    if oracle_use is _FROM_FACTORY:
        oracle_use = getattr(factory, "oracle_use", None) if isinstance(factory, type) else None
    if oracle_use not in ORACLE_USES:
        raise ValueError(f"oracle_use of agent {name!r} must be one of {ORACLE_USES}, got {oracle_use!r}")
    _REGISTRY[name] = factory
    _ORACLE_USE[name] = oracle_use


def register_policy(name: str, policy: Callable | None = None, pass_info: bool = False, overwrite: bool = False, *,
                    make: Callable | None = None) -> None:
    """Register a per-instance policy ``policy(obs_row) -> action`` as agent ``name``.

    ``make``: in place of ``policy``, ``make(scenario) -> policy``, called with the scenario of
    each run, so that one plugin serves every scenario (its observation layout and action
    bounds are ``ObservationLayout.of(scenario)`` and the robot's dynamics). With
    ``pass_info`` the policy is called as ``policy(obs_row, info_row)`` with the episode's info:
    its diagnostics (distances, contact, the humans' solver status; the keys of the docs'
    "what is in info"), never the truth, which the evaluation harness gives only to agents that
    declare ``oracle_use``."""
    if (policy is None) == (make is None):
        raise ValueError(f"register_policy({name!r}): give exactly one of policy= and make=")
    if make is None:
        if not callable(policy):
            raise ValueError(f"policy of agent {name!r} must be callable, got {type(policy).__name__}")
        register(name, lambda scenario, **kw: CallableAgent(scenario, policy, pass_info=pass_info, name=name), overwrite)
        return
    if not callable(make):
        raise ValueError(f"make of agent {name!r} must be callable (make(scenario) -> policy), got {type(make).__name__}")

    def factory(scenario, **kw):
        return CallableAgent(scenario, make(scenario), pass_info=pass_info, name=name)

    register(name, factory, overwrite)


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


def factory(name: str) -> Callable[..., Agent]:
    """The factory registered as ``name``."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown agent {name!r}; registered agents: {available()}")
    return _REGISTRY[name]


def available() -> list[str]:
    return sorted(_REGISTRY)


def oracle_use(name: str) -> str | None:
    """When the agent registered as ``name`` reads the oracle channel (``Agent.oracle_use``)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown agent {name!r}; registered agents: {available()}")
    return _ORACLE_USE[name]


def unregister(name: str) -> None:
    _REGISTRY.pop(name, None)
    _ORACLE_USE.pop(name, None)
