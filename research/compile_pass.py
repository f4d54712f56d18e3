"""Would ``torch.compile`` speed up a solver pass? The two big pieces of a pass, compiled
(inductor, static shapes) against eager, at converged solutions of the mixed instance pool
(``benchmarks/solver.py``), one thread: ``assembly.evaluate`` and ``newton.newton_matrix``.
Prints compile seconds, the largest difference to eager, and medians of eager and compiled
calls. With ``--solves B ...``: whole cold solves of the pool's first B instances with
``SolverOptions(compile=True)`` against the default, alternating in the same process (after
one untimed compiled solve per B), solves/s and the ratio. The last line is one JSON object.
Needs a C++ compiler (inductor's CPU backend).

    python research/compile_pass.py [--horizon 20] [--batch 256]
    python research/compile_pass.py --horizon 15 --solves 1 4 16 64 256
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.inference.observation_model import prediction_game
from bayes_inverse.solver import SolverOptions, assembly, solve
from bayes_inverse.solver.newton import newton_matrix

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # timing, solver: the benchmarks' helpers
from timing import median_time

from bayes_inverse.cli import positive_int
from solver import SCENARIO, instance_pool


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizon", type=positive_int, default=20)
    ap.add_argument("--batch", type=positive_int, default=256)
    ap.add_argument("--repeats", type=positive_int, default=9)
    ap.add_argument("--solves", type=positive_int, nargs="+", default=None, help="time whole solves at these batch sizes instead")
    args = ap.parse_args()
    torch.set_num_threads(1)
    game = prediction_game(SCENARIO, args.horizon)
    st = game.structure
    x0, theta, _ = instance_pool(game, args.batch, np.random.default_rng(0))
    B, T, nc = args.batch, st.T, st.nc_stage
    sol = solve(game, x0, theta)
    U, s3, l3 = sol.unknowns, sol.slacks.view(B, T, nc), sol.multipliers.view(B, T, nc)
    lin = assembly.evaluate(st, x0, theta, U, l3, s3)
    out = {"machine": platform.processor() or platform.machine(), "torch": torch.__version__, "horizon": args.horizon,
           "batch": B}
    if args.solves:
        x_all, th_all, _ = instance_pool(game, max(args.solves), np.random.default_rng(0))
        out["solves_per_s"] = {}
        for b in args.solves:
            x, th = x_all[:b], th_all[:b]
            fast = SolverOptions(compile=True)
            a, c = solve(game, x, th), solve(game, x, th, options=fast)
            diff = float((a.unknowns - c.unknowns).abs().max())
            reps = max(3, args.repeats if b <= 16 else 3)
            te, tc = [], []
            for _ in range(2):  # alternate, so drifts of a shared machine hit both
                te.append(median_time(lambda: solve(game, x, th), reps))
                tc.append(median_time(lambda: solve(game, x, th, options=fast), reps))
            e, f = float(np.median(te)), float(np.median(tc))
            out["solves_per_s"][str(b)] = {"eager": b / e, "compiled": b / f, "speed_up": e / f, "max_abs_diff": diff}
            print(f"B={b:5d}: eager {b / e:7.1f} solves/s, compiled {b / f:7.1f} solves/s ({e / f:.2f}x), "
                  f"max |dU| {diff:.1e}", flush=True)
        print(json.dumps(out))
        return
    pieces = {"evaluate": (lambda a: assembly.evaluate(st, *a), (x0, theta, U, l3, s3), lambda r: r.G),
              "newton_matrix": (lambda a: newton_matrix(st, a[0]), (lin,), lambda r: r)}
    for name, (fn, inputs, value) in pieces.items():
        compiled = torch.compile(fn, dynamic=False)
        t0 = time.perf_counter()
        got = compiled(inputs)
        seconds = time.perf_counter() - t0
        diff = float((value(got) - value(fn(inputs))).abs().max())
        eager = 1e3 * median_time(lambda: fn(inputs), args.repeats)
        fast = 1e3 * median_time(lambda: compiled(inputs), args.repeats)
        out[name] = {"compile_s": seconds, "max_abs_diff": diff, "eager_ms": eager, "compiled_ms": fast}
        print(f"{name}: compile {seconds:.1f} s, max |diff| {diff:.1e}, eager {eager:.1f} ms, compiled {fast:.1f} ms "
              f"({eager / fast:.2f}x)", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
