"""Where a solver pass spends its time: evaluation, Newton assembly, factorization, direction
solves, per-pass overhead, and the implicit backward, per batch size.

Instances: the mixed pool of ``benchmarks/solver.py`` (half initial states, half mid-episode
states of closed-loop play) of the 2-player intersection game with horizon ``--horizon``
(15: the scenario's game; 20: the prediction game of the VAE and the MLE agents), solved
once; every piece is then timed at those solutions (medians of repeats, one thread unless
``--threads``):

- ``evaluate``: rollout, sensitivities, constraint values and Jacobians, cost and constraint
  derivatives with the stage Hessians (``assembly.evaluate``, what every pass starts with);
- ``newton_matrix``: the condensed Newton matrix from those pieces;
- ``factorize``: the batched LU of that matrix;
- ``direction``: the predictor-corrector direction (two solves with the factorization and
  the constraint products);
- ``pass``: one solver iteration (a cold solve capped at four iterations minus one capped at
  one, divided by three), so ``pass - (evaluate + newton_matrix + factorize + direction)`` is the overhead of
  the loop (bookkeeping of the shrinking batch, step length, damping);
- ``backward``: the implicit backward of one solve (``autograd.grad`` of the states with
  respect to ``theta`` through a solution already computed); ``active_median`` /
  ``active_max``: the instances' strongly active rows, which border its system;
- with ``--compare-buckets`` also ``backward_one_system``: the same backward with all
  instances in one bordered system padded to the batch's largest active count (the backward
  before bucketing, ``implicit.BUCKET_ROWS = 0``), timed alternately with
  ``backward``.

Run it on a quiet machine: with other jobs on the cores the differences of medians that give
``pass`` and ``overhead`` are noise. The last line is one JSON object.

    python research/profile_pass.py [--horizon 20] [--batches 1 16 64 256]
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.inference.observation_model import prediction_game
from bayes_inverse.solver import SolverOptions, assembly, implicit, solve
from bayes_inverse.solver.interior_point import _direction
from bayes_inverse.solver.newton import newton_matrix

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # timing, solver: the benchmarks' helpers
from timing import median_time

from solver import SCENARIO, instance_pool


def profile(game, x0, theta, repeats: int, compare_buckets: bool = False) -> dict:
    st = game.structure
    B, T, nc = x0.shape[0], st.T, st.nc_stage
    sol = solve(game, x0, theta)
    U, s, lam = sol.unknowns, sol.slacks.reshape(B, -1), sol.multipliers.reshape(B, -1)
    s3, l3 = s.view(B, T, nc), lam.view(B, T, nc)
    lin = assembly.evaluate(st, x0, theta, U, l3, s3)
    K = newton_matrix(st, lin)
    rp = lin.c.reshape(B, -1) - s
    mu = (s * lam).mean(-1)
    opts = SolverOptions()
    mono = torch.zeros(B, dtype=torch.bool)
    out = {
        "evaluate": median_time(lambda: assembly.evaluate(st, x0, theta, U, l3, s3), repeats),
        "newton_matrix": median_time(lambda: newton_matrix(st, lin), repeats),
        "factorize": median_time(lambda: torch.linalg.lu_factor_ex(K), repeats),
        "direction": median_time(lambda: _direction(st, lin, K, s, lam, rp, mu, opts, mono), repeats),
    }
    one, four = SolverOptions(max_iter=1, retry=False), SolverOptions(max_iter=4, retry=False)
    out["pass"] = (median_time(lambda: solve(game, x0, theta, options=four), repeats)
                   - median_time(lambda: solve(game, x0, theta, options=one), repeats)) / 3
    out["overhead"] = out["pass"] - sum(out[k] for k in ("evaluate", "newton_matrix", "factorize", "direction"))
    th = theta.clone().requires_grad_()
    states = solve(game, x0, th).states
    def backward():
        return torch.autograd.grad(states.sum(), th, retain_graph=True)

    if compare_buckets:
        default, one, two = implicit.BUCKET_ROWS, [], []
        for _ in range(2):  # alternate the two, so drift of the machine hits both
            implicit.BUCKET_ROWS = 0  # one system for the whole batch
            one.append(median_time(backward, repeats))
            implicit.BUCKET_ROWS = default
            two.append(median_time(backward, repeats))
        out["backward"], out["backward_one_system"] = float(np.median(two)), float(np.median(one))
    else:
        out["backward"] = median_time(backward, repeats)
    res = {k: 1e3 * v for k, v in out.items()}
    active = (lam > implicit.CONDENSE_BELOW * s).sum(-1).double()
    res["active_median"], res["active_max"] = float(active.median()), float(active.max())
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizon", type=int, default=15)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compare-buckets", action="store_true",
                    help="also time the backward with one bordered system padded to the batch's largest active count")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    game = prediction_game(SCENARIO, args.horizon)
    x0, theta, _ = instance_pool(game, max(args.batches), np.random.default_rng(0))
    res = {"machine": platform.processor() or platform.machine(), "torch": torch.__version__, "threads": args.threads,
           "horizon": args.horizon, "unknowns": game.structure.M, "ms_per_call": {}}
    for B in args.batches:
        r = profile(game, x0[:B], theta[:B], args.repeats, args.compare_buckets)
        res["ms_per_call"][str(B)] = r
        print(f"B={B:5d} " + "  ".join(f"{k} {v:7.2f}" for k, v in r.items()) + "  (ms; active: rows)", flush=True)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
