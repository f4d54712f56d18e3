"""Gymnasium registration of the environments (run on ``import bayes_inverse``)."""
from __future__ import annotations

import gymnasium

ENVIRONMENTS = {
    "BayesInverse/Intersection-v0": "intersection",
    "BayesInverse/Highway-v0": "highway",
    "BayesInverse/Intersection4-v0": "intersection4",
}


def register_environments() -> None:
    for env_id, scenario in ENVIRONMENTS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point=f"bayes_inverse.envs.gym_env:{scenario}_env",
            vector_entry_point=f"bayes_inverse.envs.vector_env:{scenario}_vector_env",
        )
