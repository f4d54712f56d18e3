"""Where the warm-started solves' iterations go (issue 55, item 1).

Runs B closed-loop episodes of a scenario and counts the humans' solver iterations per step
under two robots: ``selfplay`` (every player, the robot included, plays the game of the true
parameters, which in the 2-player scenarios is GT's closed loop: the next state is then
*exactly* the one the previous plan predicted, so every extra iteration is the warm start's own
cost) and ``random`` (the robot takes uniform random actions, as in ``benchmarks/envs.py``: the
prediction is off by the robot's deviation). Each variant of ``SolverOptions`` given by
``--variant NAME=field:value,...`` is run on the same episodes; every step's solution is
checked against a cold solve from the same state (the largest control difference).

    .venv/bin/python research/warm_start_iterations.py --batch 32
    .venv/bin/python research/warm_start_iterations.py --variant small=mu_init_warm:1e-8
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.core import BatchedSimulation
from bayes_inverse.solver import SolverOptions, solve


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, fields = text.partition("=")
    kw = {}
    for item in filter(None, fields.split(",")):
        k, _, v = item.partition(":")
        kw[k] = float(v) if any(c in v for c in ".e") else int(v)
    return name, kw


def run(scenario, batch: int, seed: int, robot: str, options: SolverOptions, check_cold: bool) -> dict:
    external = () if robot == "selfplay" else None
    sim = BatchedSimulation(scenario, batch, external=external, solver_options=options)
    sim.reset(np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    sub = scenario.game.dynamics.subsystems[scenario.robot]
    lo, hi = np.asarray(sub.control_lower), np.asarray(sub.control_upper)
    iters, gaps, wall = [], [], 0.0
    while not sim.done:
        ext = None if robot == "selfplay" else {scenario.robot: rng.uniform(lo, hi, (batch, lo.size))}
        x = sim.state.clone()
        t = time.perf_counter()
        res = sim.step(ext)
        wall += time.perf_counter() - t
        iters.append(res.solver_iterations.cpu().numpy())
        if check_cold:
            cold = solve(scenario.game, x, sim.theta, options=options)
            both = cold.converged & sim.last_solution.converged
            d = (cold.controls - sim.last_solution.controls).abs().flatten(1).amax(1)
            gaps.append(float(d[both].max()) if both.any() else 0.0)
    it = np.stack(iters)
    return {"mean_iterations": float(it.mean()), "median_iterations": float(np.median(it)),
            "p90_iterations": float(np.percentile(it, 90)), "first_step_mean": float(it[0].mean()),
            "later_steps_mean": float(it[1:].mean()), "max_control_gap_to_cold": max(gaps) if gaps else None,
            "seconds": wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="intersection")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variant", action="append", default=[], help="NAME=field:value,... of SolverOptions")
    ap.add_argument("--no-cold-check", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    scenario = make_scenario(args.scenario)
    variants = [("default", {})] + [parse_variant(v) for v in args.variant]
    out = {"scenario": args.scenario, "batch": args.batch, "seed": args.seed, "results": {}}
    for name, kw in variants:
        opts = SolverOptions(**kw)
        for robot in ("selfplay", "random"):
            r = run(scenario, args.batch, args.seed, robot, opts, not args.no_cold_check)
            out["results"][f"{name}/{robot}"] = {"options": kw, **r}
            print(json.dumps({f"{name}/{robot}": r}), flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
