"""Registration of the environments (run on ``import bayes_inverse``).

Gymnasium: ``BayesInverse/Intersection-v0``, ``BayesInverse/Highway-v0``,
``BayesInverse/Intersection4-v0`` (single-agent, each with a ``vector_entry_point`` to the
native batched environment). PettingZoo (where its registry exists, 1.25+):
``pettingzoo.make("parallel", "bayes_inverse/intersection-v0")`` and ``"aec"`` likewise.
"""
from __future__ import annotations

import gymnasium

ENVIRONMENTS = {
    "BayesInverse/Intersection-v0": "intersection",
    "BayesInverse/Highway-v0": "highway",
    "BayesInverse/Intersection4-v0": "intersection4",
}
PETTINGZOO_ENVIRONMENTS = {f"bayes_inverse/{name}-v0": name for name in ENVIRONMENTS.values()}


def register_environments() -> None:
    for env_id, scenario in ENVIRONMENTS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point=f"bayes_inverse.envs.gym_env:{scenario}_env",
                vector_entry_point=f"bayes_inverse.envs.vector_env:{scenario}_vector_env",
            )
    try:
        import pettingzoo
    except ImportError:  # pragma: no cover
        return
    if not hasattr(pettingzoo, "register"):  # pragma: no cover - older PettingZoo without a registry
        return
    for env_id, scenario in PETTINGZOO_ENVIRONMENTS.items():
        for kind in ("parallel", "aec"):
            registry = pettingzoo.parallel_registry if kind == "parallel" else pettingzoo.aec_registry
            if env_id not in registry:
                pettingzoo.register(kind, env_id, entry_point=f"bayes_inverse.envs.{scenario}_v0:{'parallel_env' if kind == 'parallel' else 'env'}")
