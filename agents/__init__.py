"""Robot agents: the protocol, the registry, and the paper's planners.

``make("B-PinE", scenario)`` builds a registered agent; ``available()`` lists them;
``register(name, factory)`` and ``register_policy(name, policy)`` add your own. The paper's
planners are registered on import: GT, B-PinE, B-MAP, R-MLE, BP-MLE, St-BP; beyond the paper,
B-Cont (a contingency planner), R-MLE-ref / BP-MLE-ref (the MLE baselines with the
reference's shorter observation model, for ablations) and PPO (a shipped policy trained by
reinforcement learning, ``learned.py``; intersection only).
"""
from .base import Agent, CallableAgent
from .learned import LearnedPolicy
from .planners import (
    PAPER_AGENTS,
    BayesContingency,
    BayesMAP,
    BayesPinE,
    GamePlanner,
    GroundTruth,
    PriorMLE,
    RandomMLE,
    StaticPrior,
)
from .registry import available, make, oracle_use, register, register_policy, unregister
from .settings import PlannerSettings

__all__ = [
    "PAPER_AGENTS",
    "Agent",
    "BayesContingency",
    "BayesMAP",
    "BayesPinE",
    "CallableAgent",
    "GamePlanner",
    "GroundTruth",
    "LearnedPolicy",
    "PlannerSettings",
    "PriorMLE",
    "RandomMLE",
    "StaticPrior",
    "available",
    "make",
    "oracle_use",
    "register",
    "register_policy",
    "unregister",
]
