"""The implicit backward of the MLE's prediction game with bordered systems bucketed by active
count (``solver.implicit.BUCKET_ROWS``) against one system padded to the batch's largest count.

Windows: random windows of a dataset; the estimates after ``--steps`` MLE gradient steps from
uniform guesses (the MLE's iterates, where many speed and acceleration bounds are strongly
active). At those estimates one solve is recorded and its backward (``autograd.grad`` of the
MLE loss) is timed with both settings alternately in one process (medians of ``--repeats``,
three alternations, one thread). Prints the active counts, both times, their ratio and the
largest difference of the gradients; the last line is one JSON object.

    python research/backward_buckets.py [--dataset data/intersection.npz] [--batches 16 64 250]
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.envs.scenarios import make_scenario
from bayes_inverse.inference.mle import MLEstimator
from bayes_inverse.solver import implicit

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # timing, solver: the benchmarks' helpers
from timing import median_time

from bayes_inverse.cli import positive_int


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="data/intersection.npz")
    ap.add_argument("--batches", type=positive_int, nargs="+", default=[16, 64, 250])
    ap.add_argument("--steps", type=positive_int, default=10)
    ap.add_argument("--repeats", type=positive_int, default=5)
    ap.add_argument("--horizon", type=positive_int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = WindowDataset.load(args.dataset)
    sc = make_scenario(data.config["scenario"])
    mle = MLEstimator(sc, prediction_horizon=args.horizon)
    rng = np.random.default_rng(0)
    default = implicit.BUCKET_ROWS
    res = {"machine": platform.processor() or platform.machine(), "torch": torch.__version__, "bucket_rows": default, "ms": {}}
    for B in args.batches:
        r = np.sort(rng.choice(len(data.windows), B, replace=False))
        win, before = torch.as_tensor(data.windows[r]), torch.as_tensor(data.before[r])
        known = sc.known_parameters(torch.as_tensor(data.theta[r]))
        est, _, sol = mle.update(mle.uniform_guess(B, torch.Generator().manual_seed(0)), win, before, known, steps=args.steps)
        e = mle.clamp(est.double()).requires_grad_()
        loss, sol = mle.loss(e, win, before, known, warm_start=sol)
        counts = (sol.multipliers.reshape(B, -1) > implicit.CONDENSE_BELOW * sol.slacks.reshape(B, -1)).sum(-1).double()

        def backward():
            return torch.autograd.grad(loss.sum(), e, retain_graph=True)[0]

        one, buckets = [], []
        try:
            for _ in range(3):
                implicit.BUCKET_ROWS = 0  # one system for the whole batch
                one.append(median_time(backward, args.repeats))
                g_one = backward()
                implicit.BUCKET_ROWS = default
                buckets.append(median_time(backward, args.repeats))
                g_buckets = backward()
        finally:
            implicit.BUCKET_ROWS = default
        row = {"active_median": float(counts.median()), "active_max": float(counts.max()),
               "one_system": 1e3 * float(np.median(one)), "buckets": 1e3 * float(np.median(buckets)),
               "max_gradient_difference": float((g_one - g_buckets).abs().max())}
        row["speedup"] = row["one_system"] / row["buckets"]
        res["ms"][str(B)] = row
        print(f"B={B}: active rows median {row['active_median']:.0f}, max {row['active_max']:.0f}; backward one system "
              f"{row['one_system']:.1f} ms, buckets {row['buckets']:.1f} ms ({row['speedup']:.2f}x); "
              f"gradients within {row['max_gradient_difference']:.1e}", flush=True)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
