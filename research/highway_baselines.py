"""Plugin (issue 53): the simple highway policies the highway PPO is compared with.

``zero-action``: no acceleration (the robot starts at its reference speed, so this holds it
until the human pushes nothing; nothing is observed). ``constant-speed``: the acceleration that
brings the robot's speed to its reference speed ``v_ref`` (read from the observation's
``known`` field) in one step, within the acceleration bounds. Both read only the observation.
Run from the repository root with this folder on the path::

    PYTHONPATH=research .venv/bin/python evaluate.py --scenario highway --plugin highway_baselines \\
        --agents GT PPO zero-action constant-speed --trials 200 --out runs/highway_ppo_200
"""
from __future__ import annotations

import numpy as np
from bayes_inverse.agents import register_policy
from bayes_inverse.envs import ObservationLayout


def _zero(scenario):
    m = scenario.game.dynamics.subsystems[scenario.robot].control_dim
    return lambda obs: np.zeros(m)


def _constant_speed(scenario):
    if scenario.name != "highway":
        raise ValueError(f"constant-speed drives the highway, not {scenario.name!r}")
    layout = ObservationLayout.of(scenario)
    robot = scenario.game.dynamics.subsystems[scenario.robot]
    lo, hi, dt = robot.control_lower[0], robot.control_upper[0], robot.dt

    def policy(obs):
        v, v_ref = layout.get(obs, "robot.v"), layout.get(obs, "robot.v_ref")
        return np.clip(np.atleast_1d((v_ref - v) / dt), lo, hi)

    return policy


register_policy("zero-action", make=_zero, overwrite=True)
register_policy("constant-speed", make=_constant_speed, overwrite=True)
