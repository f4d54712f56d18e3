"""Where B-PinE's decision time goes at B = 1, and what common random numbers would buy (issue 55).

B-PinE draws a fresh posterior sample set (1000 samples) and a fresh k-means seeding at every
step, so its two hypotheses jitter from one step to the next by their Monte Carlo error, and
the robot's multi-hypothesis game, warm-started from the previous plan, re-solves a game whose
parameters moved. ``--crn`` replays each episode's random stream from the same point at every
step (common random numbers across steps: each step's samples are still draws of that step's
posterior, their errors are correlated in time). Prints the robot solve's iterations and
``act``'s wall time, both ways, over the same seeded episodes; one torch thread.

    .venv/bin/python research/bpine_latency.py --episodes 4
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from bayes_inverse.agents import make
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv


def run(scenario, episodes: int, crn: bool) -> dict:
    iters, times, dist = [], [], []
    for seed in range(episodes):
        agent = make("B-PinE", scenario, seed=seed)
        env = BayesInverseVectorEnv(num_envs=1, scenario=scenario, terminate_on_contact=False)
        obs, info = env.reset(seed=seed)
        agent.reset(obs, info, seeds=[seed])
        start = [g.get_state() for g in agent.generator.generators]
        for _ in range(scenario.episode_steps):
            if crn:
                for g, s in zip(agent.generator.generators, start):
                    g.set_state(s)
            t = time.perf_counter()
            u = agent.act(obs, info)
            times.append(time.perf_counter() - t)
            iters.append(int(agent.last_solution.iterations.max()))
            obs, _, _, _, info = env.step(u)
        dist.append(float(env.sim.min_distance[0, scenario.robot].min()))
    return {"iterations_mean": float(np.mean(iters)), "iterations_median": float(np.median(iters)),
            "iterations_p90": float(np.percentile(iters, 90)), "act_median_ms": 1e3 * float(np.median(times)),
            "act_p90_ms": 1e3 * float(np.percentile(times, 90)), "min_distance": dist}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="intersection")
    ap.add_argument("--episodes", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(1)
    sc = make_scenario(args.scenario)
    out = {"scenario": args.scenario, "episodes": args.episodes,
           "fresh": run(sc, args.episodes, False), "crn": run(sc, args.episodes, True)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
