"""Measurement (issue 53): how often does GT's closed loop make contact, under each definition,
and how close to its goal does it end?

GT's closed loop is the scenario's simulation with every player internal (``BatchedSimulation``
with no external player): the robot, like the humans, plays the game of the true parameters
from the current state and applies its first control, as the GT agent does. Episodes drawn by
``scenario.sample_episodes`` from ``--seed``, full length (no termination). Per scenario: the
share of episodes with a step in contact by the scenario's own definition (``scenario.contact``,
the environments' ``info["contact"]`` and ``terminate_on_contact``), at ``d < r`` and
``d < 2r`` of the study's contact radius (``evaluation.analysis.contact_radius``), each with
its Wilson 95 % interval; the robot's closest approach; its return (the environments' reward,
summed over the episode: median, p10, p90); and, where the scenario has a goal, the
robot's distance to it at the episode's end (median, p90, max) and the share within
``goal_tolerance`` (``info["is_success"]``). ::

    python research/gt_contact.py --scenarios intersection highway merge intersection4 --episodes 200
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from bayes_inverse.envs import BatchedSimulation
from bayes_inverse.envs.scenarios import make_scenario
from bayes_inverse.evaluation.analysis import contact_radius, wilson_interval
from result_output import emit


def share(mask) -> dict:
    k, n = int(np.sum(mask)), len(mask)
    lo, hi = wilson_interval(k, n)
    return {"percent": 100 * k / n, "ci95": [100 * lo, 100 * hi], "episodes": k}


def measure(name: str, episodes: int, seed: int, batch: int) -> dict:
    sc = make_scenario(name)
    rng = np.random.default_rng(seed)
    own, dist, final_goal, returns = [], [], [], []
    t0 = time.perf_counter()
    for lo in range(0, episodes, batch):
        n = min(batch, episodes - lo)
        x0, theta, modes = sc.sample_episodes(rng, n)
        sim = BatchedSimulation(sc, n, external=())
        sim.reset(None, x0=x0, theta=theta, modes=modes)
        ret = torch.zeros(n, dtype=torch.float64)
        while not sim.done:
            ret += sim.step({}).rewards[:, sc.robot]
        returns.append(ret.numpy())
        own.append((sim.contact_steps > 0).numpy())
        dist.append(sim.min_distance[:, sc.robot].min(-1).values.numpy())
        goal = sc.goal_position(sim.theta)
        if goal is not None:
            pos = sc.positions(sim.state)[:, sc.robot]
            final_goal.append((pos - goal).norm(dim=-1).numpy())
    own, dist = np.concatenate(own), np.concatenate(dist)
    out = {"episodes": episodes, "seconds": time.perf_counter() - t0, "contact_definition": sc.contact_definition,
           "contact_distance": sc.contact_distance, "own_definition": share(own),
           "closest_approach": {"median": float(np.median(dist)), "min": float(dist.min())}}
    ret = np.concatenate(returns)
    out["robot_return"] = {"median": float(np.median(ret)), "p10": float(np.quantile(ret, 0.1)),
                           "p90": float(np.quantile(ret, 0.9))}
    r = contact_radius(sc)
    if r is not None:
        out["study_r"] = r["r"]
        out["d_below_r"] = share(dist < r["r"])
        out["d_below_2r"] = share(dist < 2 * r["r"])
    if final_goal:
        g = np.concatenate(final_goal)
        out["final_goal_distance"] = {"median": float(np.median(g)), "p90": float(np.quantile(g, 0.9)), "max": float(g.max())}
        out["goal_tolerance"] = sc.goal_tolerance
        out["within_goal_tolerance"] = share(g <= sc.goal_tolerance)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=["intersection", "highway", "merge", "intersection4"])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    emit({name: measure(name, a.episodes, a.seed, a.batch) for name in a.scenarios}, a.out)


if __name__ == "__main__":
    main()
