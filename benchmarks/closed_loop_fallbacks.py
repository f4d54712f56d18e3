"""Experiment (issue: inference quality): how often does the closed-loop replay of a window at the
true parameters have a failed re-plan, and does that rollout still reproduce the window?

The episodes' simulation brakes on a step whose solve failed (``BatchedSimulation``), and so
does ``rollout_window``. The ``closed_loop`` prediction counts such a rollout as no prediction
(likelihood 0); ``closed_loop_braking`` counts it. At the truth, a rollout with a fallback that
reproduces the window means the strict prediction gives the truth likelihood 0 on that window.
Per window of a dataset (``--windows``, spread evenly): the truth's rollout, its fallback steps,
and the largest absolute error of its window against the data's, for rollouts with and without
a fallback. ::

    python benchmarks/closed_loop_fallbacks.py --dataset data/intersection4.npz --windows 128
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.envs.scenarios import make_scenario
from bayes_inverse.inference.observation_model import rollout_window


def truth_rollouts(data: WindowDataset, windows: int, batch: int = 128) -> dict:
    """The truth's closed-loop rollouts of ``windows`` windows of ``data`` (evenly spread rows)."""
    sc = make_scenario(data.config["scenario"])
    sc.check_config(data.config, what="dataset")
    rows = np.unique(np.round(np.linspace(0, len(data) - 1, windows)).astype(np.int64))
    err, fallbacks = np.empty(len(rows)), np.empty(len(rows), dtype=np.int64)
    t0 = time.perf_counter()
    for lo in range(0, len(rows), batch):
        r = rows[lo : lo + batch]
        theta = torch.as_tensor(data.theta[r])
        y, rep = rollout_window(sc, torch.as_tensor(np.asarray(sc.hidden(data.theta[r]))), torch.as_tensor(data.before[r]),
                                sc.known_parameters(theta))
        err[lo : lo + len(r)] = np.abs(y.numpy() - data.windows[r]).reshape(len(r), -1).max(1)
        fallbacks[lo : lo + len(r)] = rep.fallback_steps.numpy()
    seconds = time.perf_counter() - t0
    fb = fallbacks > 0

    def summary(m):
        e = err[m]
        return {"windows": int(m.sum()), "median_max_error": float(np.median(e)) if len(e) else None,
                "max_error": float(e.max()) if len(e) else None,
                "share_within_1e-3": float((e < 1e-3).mean()) if len(e) else None}

    return {"scenario": sc.name, "windows": len(rows), "seconds": seconds, "rollouts_per_second": len(rows) / seconds,
            "with_fallback_percent": float(100 * fb.mean()), "fallback_steps_mean_where_any": float(fallbacks[fb].mean()) if fb.any() else 0.0,
            "without_fallback": summary(~fb), "with_fallback": summary(fb)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--windows", type=int, default=128)
    ap.add_argument("--batch", type=int, default=128, help="rollouts per batched call")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = {"dataset": args.dataset, **truth_rollouts(WindowDataset.load(args.dataset), args.windows, args.batch)}
    text = json.dumps(out, indent=1)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    print(text)


if __name__ == "__main__":
    main()
