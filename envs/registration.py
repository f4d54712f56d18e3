"""Registration of the environments (run on ``import bayes_inverse``), one per entry of the
scenario table ``envs.scenarios.SCENARIOS``.

Gymnasium: ``BayesInverse/<env_name>-v<version>`` (``BayesInverse/Intersection-v0``,
``BayesInverse/Highway-v0``, ``BayesInverse/Intersection4-v0``): the single-agent
``BayesInverseEnv``, with the native batched ``BayesInverseVectorEnv`` as its
``vector_entry_point``. PettingZoo (where its registry exists, 1.25+):
``pettingzoo.make("parallel", "bayes_inverse/intersection-v0")`` and ``"aec"`` likewise. A new
scenario in the table is registered without an edit here.
"""
from __future__ import annotations

import gymnasium

from .scenarios import SCENARIOS

#: Gymnasium id -> scenario name
ENVIRONMENTS = {cls.gym_id(): name for name, cls in SCENARIOS.items()}
#: PettingZoo id -> scenario name
PETTINGZOO_ENVIRONMENTS = {f"bayes_inverse/{name}-v{cls.version}": name for name, cls in SCENARIOS.items()}


def register_environments() -> None:
    for env_id, scenario in ENVIRONMENTS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="bayes_inverse.envs.gym_env:BayesInverseEnv",
                vector_entry_point="bayes_inverse.envs.vector_env:BayesInverseVectorEnv",
                kwargs={"scenario": scenario},
                # the episode's length, in the spec as Gymnasium users expect (the env truncates there itself too)
                max_episode_steps=SCENARIOS[scenario]().episode_steps,
            )
    try:
        import pettingzoo
    except ImportError:  # pragma: no cover
        return
    if not hasattr(pettingzoo, "register"):  # pragma: no cover - older PettingZoo without a registry
        return
    for env_id, scenario in PETTINGZOO_ENVIRONMENTS.items():
        for kind, entry in (("parallel", "BayesInverseParallelEnv"), ("aec", "aec_env")):
            registry = pettingzoo.parallel_registry if kind == "parallel" else pettingzoo.aec_registry
            if env_id not in registry:
                pettingzoo.register(kind, env_id, entry_point=f"bayes_inverse.envs.parallel_env:{entry}",
                                    kwargs={"scenario": scenario})
