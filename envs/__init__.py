"""Driving environments: scenarios, the batched simulation core, Gymnasium and PettingZoo shells.

- ``scenarios``: what each scenario declares (game, hidden parameters and prior, initial
  states, observations, episode length).
- ``core.BatchedSimulation``: B episodes in lockstep, humans by model-predictive game play;
  ``checks``: the checks of what callers pass it; ``noise``: observation noise.
- ``gym_env.BayesInverseEnv`` / ``vector_env.BayesInverseVectorEnv``: Gymnasium single-agent
  and native vector environments (registered as ``BayesInverse/Intersection-v0`` & co.).
- ``parallel_env.BayesInverseParallelEnv``: PettingZoo parallel environments
  (``intersection_v0``, ``highway_v0``, ``intersection4_v0``, ``merge_v0``).
- ``datasets``: closed-loop ground-truth episodes sliced into observation windows.
- ``rendering``: frames, overlays, GIF/MP4 export (matplotlib, imported when used).
"""
from .core import BatchedSimulation
from .observation import ObservationLayout
from .scenarios import SCENARIOS, Scenario, make_scenario

__all__ = ["SCENARIOS", "BatchedSimulation", "ObservationLayout", "Scenario", "make_scenario"]
