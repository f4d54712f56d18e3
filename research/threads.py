"""Torch threads benchmark: one process, a fixed workload, at ``torch.set_num_threads(1)`` and 2.

Workload: one cold batched solve (``bayes_inverse.solver.solve``) of the 2-player intersection
game on ``--batch`` instances from the scenario's initial-state and goal distributions, and a
short rollout of the native vector env (``--envs`` intersection episodes, ``--steps`` steps,
zero robot actions: the cost is the humans' game solves). Each is timed as the median of
``--repeats`` runs per thread count, after a warm-up. With ``--processes P`` it also runs P
copies of the solve at once (each at the given thread count), the case of several busy torch
processes sharing the cores. The last line is one JSON object.

    python research/threads.py                 # about a minute on 2 cores
    python research/threads.py --processes 3
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs.scenarios import IntersectionScenario
from bayes_inverse.solver import solve

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # timing, solver: the benchmarks' helpers
from timing import median_time

SCENARIO = IntersectionScenario()


def instances(batch: int, seed: int):
    rng = np.random.default_rng(seed)
    x = torch.as_tensor(SCENARIO.sample_initial_states(rng, batch))
    theta = torch.as_tensor(SCENARIO.sample_parameters(rng, batch)[0])
    return x, theta


def rollout(envs: int, steps: int, seed: int) -> None:
    from bayes_inverse.envs.vector_env import BayesInverseVectorEnv

    env = BayesInverseVectorEnv(num_envs=envs, scenario="intersection")
    env.reset(seed=seed)
    zero = np.zeros((envs, 2))
    for _ in range(steps):
        env.step(zero)


def concurrent_solves(processes: int, threads: int, batch: int, seed: int) -> float:
    """Median over ``processes`` simultaneous processes of one solve's wall time (after warm-up)."""
    code = (
        "import sys, time, torch\n"
        f"torch.set_num_threads({threads})\n"
        "sys.path.insert(0, sys.argv[1])\n"
        "from threads import instances, SCENARIO\nfrom bayes_inverse.solver import solve\n"
        f"x, th = instances({batch}, {seed})\nsolve(SCENARIO.game, x, th)\n"
        "print('ready', flush=True); sys.stdin.readline()\n"
        "ts = []\n"
        "for _ in range(3):\n    t = time.perf_counter(); solve(SCENARIO.game, x, th); ts.append(time.perf_counter() - t)\n"
        "print(sorted(ts)[1], flush=True)\n")
    here = os.path.dirname(os.path.abspath(__file__))
    procs = [subprocess.Popen([sys.executable, "-c", code, here], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for _ in range(processes)]
    for p in procs:  # start timing only once every process is warm
        assert p.stdout.readline().strip() == "ready"
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    times = [float(p.stdout.readline()) for p in procs]
    for p in procs:
        p.wait()
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--processes", type=int, default=0, help="also time this many concurrent solving processes")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    x, theta = instances(args.batch, args.seed)
    game = SCENARIO.game
    out = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "torch": torch.__version__,
           "default_threads": torch.get_num_threads(), "batch": args.batch, "envs": args.envs, "steps": args.steps,
           "repeats": args.repeats, "load_average_before": os.getloadavg()[0], "solve_seconds": {}, "rollout_seconds": {}}
    for n in args.threads:
        torch.set_num_threads(n)
        t0 = time.perf_counter()
        out["solve_seconds"][str(n)] = median_time(lambda: solve(game, x, theta), args.repeats)
        out["rollout_seconds"][str(n)] = median_time(lambda: rollout(args.envs, args.steps, args.seed), args.repeats)
        print(f"threads {n}: solve B={args.batch} {out['solve_seconds'][str(n)]:.3f} s, "
              f"rollout {args.envs} envs x {args.steps} steps {out['rollout_seconds'][str(n)]:.3f} s "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    if args.processes:
        out["processes"] = args.processes
        out["concurrent_solve_seconds"] = {}
        for n in args.threads:
            s = concurrent_solves(args.processes, n, args.batch, args.seed)
            out["concurrent_solve_seconds"][str(n)] = s
            print(f"{args.processes} processes x {n} threads: solve {s:.3f} s each", flush=True)
    out["load_average_after"] = os.getloadavg()[0]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
