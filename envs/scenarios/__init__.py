"""Driving scenarios: the games they induce, priors, initial states, observations.

``make_scenario(name)`` builds one of ``SCENARIOS``: "intersection" (the paper's 2-player
planning experiment), "highway" (1-D, two double integrators) and "intersection4" (robot and
three humans), "merge" (an on-ramp merge, the human's hidden merge preference; written with
autodiff terms); ``make_scenario("intersection", road_width=0.45)`` configures one (keyword
arguments go to the scenario's constructor). The evaluation profiles that configure
scenarios, environments and agents for a study live in the evaluation layer
(``bayes_inverse.evaluation.profiles``).
"""
from .base import ObservedComponent, Scenario
from .highway import HighwayConfig, HighwayScenario
from .intersection import IntersectionConfig, IntersectionScenario
from .intersection4 import Intersection4Config, Intersection4Scenario
from .merge import MergeConfig, MergeScenario

SCENARIOS = {"intersection": IntersectionScenario, "highway": HighwayScenario, "intersection4": Intersection4Scenario,
             "merge": MergeScenario}


def make_scenario(name: str, **kwargs) -> Scenario:
    try:
        cls = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; scenarios are {sorted(SCENARIOS)}") from None
    return cls(**kwargs)


__all__ = ["SCENARIOS", "HighwayConfig", "HighwayScenario", "Intersection4Config", "Intersection4Scenario", "IntersectionConfig", "IntersectionScenario", "MergeConfig", "MergeScenario", "ObservedComponent", "Scenario", "make_scenario"]
