"""How a learned policy drives under the simulation's physical limits (issue 53, item 7).

Runs ``--episodes`` full-length episodes (``terminate_on_contact=False``, the study's protocol)
of the native vector environment with the policy file(s) given and reports, per file: the
episode return (median, p10, p90), the share of steps whose action the simulation limited
(``info["clipped_actions"]``), the largest robot speed, contact (any step with
``info["contact"]``) and, where the scenario has a goal, success (``info["is_success"]``).

    .venv/bin/python research/policy_physics.py agents/policies/ppo_intersection.pt
    .venv/bin/python research/policy_physics.py --scenario highway agents/policies/ppo_highway.pt
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from bayes_inverse.agents.learned import LearnedPolicy
from bayes_inverse.envs import ObservationLayout, make_scenario
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv


def drive(scenario, path: str, episodes: int, seed: int) -> dict:
    env = BayesInverseVectorEnv(num_envs=episodes, scenario=scenario, terminate_on_contact=False)
    layout = ObservationLayout.of(scenario)
    agent = LearnedPolicy(scenario, path=path)
    obs, info = env.reset(seed=seed)
    agent.reset(obs, info)
    ret = np.zeros(episodes)
    vmax = np.abs(layout.get(obs, "robot.v"))
    contact = np.zeros(episodes, dtype=bool)
    clipped = success = None
    for _ in range(scenario.episode_steps):
        obs, r, term, trunc, info = env.step(agent.act(obs, info))
        ret += r
        vmax = np.maximum(vmax, np.abs(layout.get(obs, "robot.v")))
        contact |= np.asarray(info["contact"], dtype=bool)
        clipped = np.asarray(info["clipped_actions"])
        if trunc.all():
            success = info.get("is_success")
            break
    out = {"policy": path, "episodes": episodes, "return_median": float(np.median(ret)),
           "return_p10": float(np.percentile(ret, 10)), "return_p90": float(np.percentile(ret, 90)),
           "limited_step_share": float(clipped.sum() / (episodes * scenario.episode_steps)),
           "episodes_with_a_limited_step": float(np.mean(clipped > 0)),
           "max_speed": float(vmax.max()), "max_speed_median": float(np.median(vmax)),
           "contact_share": float(contact.mean())}
    if success is not None:
        out["success_share"] = float(np.mean(np.asarray(success, dtype=bool)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("policies", nargs="+", help="policy files (.pt with its .json)")
    ap.add_argument("--scenario", default="intersection")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    scenario = make_scenario(args.scenario)
    for path in args.policies:
        print(json.dumps(drive(scenario, path, args.episodes, args.seed)), flush=True)


if __name__ == "__main__":
    main()
