"""Agent benchmark: a robot's decision latency and the closed loop's solver iterations.

- ``latency``: wall time of ``agent.act`` for one episode (B = 1) of the 2-player intersection,
  per paper agent, median and p90 over the steps at which the agent plans with its inference
  (after the first window's GT warm-up), and over all steps;
- ``per_step``: ``agent.act`` at B = 32 (one study chunk's episodes), median seconds per
  simulated step, for the MLE agents with both estimators (``gauss-newton``, the default
  profile's, and ``gradient``, the original's 10 clipped steps) measured in the same run, so
  their ratio is the Gauss-Newton speed-up;
- ``closed_loop_iterations``: the humans' mean solver iterations per environment step with
  GT driving the robot (B = 32) and with random robot actions (``benchmarks/envs.py``'s robot);
- with ``--compile``, also GT's and B-PinE's latency with the solver's compiled kernels
  (``SolverOptions(compile=True)``; one untimed episode compiles them first, 1-2 minutes).

Each agent runs the same seeded episodes; one torch thread. The last line of the output is
one JSON object with all figures.

    python benchmarks/agents.py            # a few minutes
    python benchmarks/agents.py --quick    # fewer agents and episodes
    python benchmarks/agents.py --compile  # and the compiled latency
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch
from bayes_inverse.agents import PAPER_AGENTS, PlannerSettings, make
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv
from bayes_inverse.solver import SolverOptions

ESTIMATORS = {"gauss-newton": (("method", "gauss-newton"),), "gradient": (("method", "gradient"),)}


def act_times(scenario, name: str, batch: int, seed: int, **kwargs) -> dict:
    """Wall times of ``agent.act`` over one episode of ``batch`` environments."""
    agent = make(name, scenario, seed=seed, **kwargs)
    env = BayesInverseVectorEnv(num_envs=batch, scenario=scenario, oracle=agent.oracle_use is not None,
                                terminate_on_contact=False)
    obs, info = env.reset(seed=seed)
    agent.reset(obs, info, seeds=list(range(seed, seed + batch)))
    every, planning, iters = [], [], []
    for _ in range(scenario.episode_steps):
        t = time.perf_counter()
        u = agent.act(obs, info)
        dt = time.perf_counter() - t
        every.append(dt)
        step = getattr(agent, "last_step", {}) or {}
        if not np.asarray(step.get("gt_warmup", False)).all():
            planning.append(dt)
        obs, _, _, _, info = env.step(u)
        iters.append(np.asarray(info["human_solver_iterations"]))
    timed = planning or every
    return {"median_ms": 1e3 * statistics.median(timed), "p90_ms": 1e3 * float(np.percentile(timed, 90)),
            "all_steps_median_ms": 1e3 * statistics.median(every), "steps_timed": len(timed),
            "human_mean_iterations": float(np.mean(np.stack(iters)))}


def random_robot_iterations(scenario, batch: int, seed: int) -> float:
    env = BayesInverseVectorEnv(num_envs=batch, scenario=scenario, terminate_on_contact=False)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    iters = []
    for _ in range(scenario.episode_steps):
        _, _, _, _, info = env.step(env.action_space.sample())
        iters.append(np.asarray(info["human_solver_iterations"]))
    return float(np.mean(np.stack(iters)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="intersection")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=32, help="environments of the per-step and iteration figures")
    ap.add_argument("--quick", action="store_true", help="GT, B-PinE and R-MLE only, B = 8")
    ap.add_argument("--compile", action="store_true", help="also GT's and B-PinE's latency with compiled kernels")
    args = ap.parse_args()
    torch.set_num_threads(1)
    sc = make_scenario(args.scenario)
    names = ("GT", "B-PinE", "R-MLE") if args.quick else PAPER_AGENTS
    batch = 8 if args.quick else args.batch
    out = {"scenario": args.scenario, "seed": args.seed, "latency": {}, "per_step": {}}
    for name in names:
        out["latency"][name] = act_times(sc, name, 1, args.seed)
        r = out["latency"][name]
        print(f"B=1 {name:7s} median {r['median_ms']:7.1f} ms  p90 {r['p90_ms']:7.1f} ms", flush=True)
    if args.compile:
        out["latency_compiled"] = {}
        for name in ("GT", "B-PinE"):
            opts = SolverOptions(compile=True)
            act_times(sc, name, 1, args.seed, solver_options=opts)  # compiles the kernels
            out["latency_compiled"][name] = r = act_times(sc, name, 1, args.seed, solver_options=opts)
            print(f"B=1 {name:7s} compiled: median {r['median_ms']:7.1f} ms  p90 {r['p90_ms']:7.1f} ms", flush=True)
    for name in ("R-MLE", "BP-MLE") if not args.quick else ("R-MLE",):
        for est, kv in ESTIMATORS.items():
            r = act_times(sc, name, batch, args.seed, settings=PlannerSettings(mle=kv))
            out["per_step"][f"{name}/{est}"] = {"batch": batch, "seconds_per_step_median": r["median_ms"] / 1e3}
        g, gn = (out["per_step"][f"{name}/{e}"]["seconds_per_step_median"] for e in ("gradient", "gauss-newton"))
        out["per_step"][f"{name}/speedup"] = g / gn
        print(f"B={batch} {name}: gradient {g:.3f} s/step, gauss-newton {gn:.3f} s/step, {g / gn:.2f}x", flush=True)
    gt = act_times(sc, "GT", batch, args.seed)
    out["closed_loop_iterations"] = {"batch": batch, "gt": gt["human_mean_iterations"],
                                     "random": random_robot_iterations(sc, batch, args.seed)}
    print(f"humans' mean iterations per step: GT robot {out['closed_loop_iterations']['gt']:.2f}, "
          f"random robot {out['closed_loop_iterations']['random']:.2f}", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
