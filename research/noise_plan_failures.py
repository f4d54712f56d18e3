"""How often GT's own plans fail on noisy observed states (issue 56).

GT plans with the true parameters from the observation's ``state``; with observation noise
that state is noisy. For each level S (z-scored units of the scenario's paper VAE, as in
``noise_pilot.py``) runs ``--episodes`` GT episodes in one batch and prints the share of the
robot's solves that did not converge, over the episode and over its first 15 steps, with the
solver statuses. ``--lane-margin M`` (intersection only) tests the cause: before GT plans, the
human's observed ``px`` is moved back inside its incoming lane's wall, ``px <= -r - M``,
while the human is still north of the crossing lane (``py > -r``).

    .venv/bin/python research/noise_plan_failures.py --levels 0 0.03 0.1 0.3 --episodes 16
    .venv/bin/python research/noise_plan_failures.py --levels 0.1 0.3 --lane-margin 0.005
    .venv/bin/python research/noise_plan_failures.py --levels 0.03 0.1 0.3 --start-state admissible

``--start-state admissible`` plans with ``PlannerSettings(start_state="admissible")``, the
library's version of the clamp (``Scenario.admissible_states``).
"""
from __future__ import annotations

import argparse
import collections
import json

import numpy as np
import torch
from bayes_inverse.agents import PlannerSettings, make
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv
from bayes_inverse.solver.result import Status
from noise_pilot import noise_of


def lane_clamped(game_states, r: float, margin: float):
    """``game_states`` with the human's ``px`` (state entry 4) kept inside its incoming lane."""
    def states(game, x):
        x = x.clone()
        north = x[:, 5] > -r
        x[:, 4] = torch.where(north, x[:, 4].clamp(max=-r - margin), x[:, 4])
        return game_states(game, x)
    return states


def failures(sc, s: float, episodes: int, lane_margin: float | None = None, start_state: str = "observed") -> dict:
    agent = make("GT", sc, seed=0, settings=PlannerSettings(start_state=start_state))
    if lane_margin is not None:
        agent.game_states = lane_clamped(agent.game_states, 0.08, lane_margin)
    env = BayesInverseVectorEnv(num_envs=episodes, scenario=sc, oracle=True, terminate_on_contact=False,
                                observation_noise=noise_of(sc, s) or 0.0)
    obs, info = env.reset(seed=list(range(episodes)))
    agent.reset(obs, info, seeds=list(range(episodes)))
    statuses, failed = collections.Counter(), np.zeros(sc.episode_steps)
    for t in range(sc.episode_steps):
        u = agent.act(obs, info)
        statuses.update(Status(int(v)).name for v in agent.last_solution.status)
        failed[t] = float((~agent.last_solution.converged).sum())
        obs, _, _, _, info = env.step(u)
    return {"not_converged_share": failed.sum() / (sc.episode_steps * episodes),
            "first_15_steps_share": failed[:15].sum() / (15 * episodes), "statuses": dict(statuses)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="intersection")
    ap.add_argument("--levels", type=float, nargs="+", default=[0.0, 0.03, 0.1, 0.3])
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--lane-margin", type=float, default=None, help="intersection: clamp the human's px inside its lane")
    ap.add_argument("--start-state", default="observed", choices=["observed", "admissible"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    sc = make_scenario(args.scenario)
    for s in args.levels:
        res = failures(sc, s, args.episodes, args.lane_margin, args.start_state)
        print(json.dumps({"level": s, "lane_margin": args.lane_margin, "start_state": args.start_state, **res}), flush=True)


if __name__ == "__main__":
    main()
