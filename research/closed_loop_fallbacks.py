"""Experiment (issue: inference quality): how often does the closed-loop replay of a window at the
true parameters have a failed re-plan, and does that rollout still reproduce the window?

The episodes' simulation brakes on a step whose solve failed (``BatchedSimulation``), and so
does ``rollout_window``. The ``closed_loop`` prediction counts such a rollout as no prediction
(likelihood 0); ``closed_loop_braking`` counts it. At the truth, a rollout with a fallback that
reproduces the window means the strict prediction gives the truth likelihood 0 on that window.
Per window of a dataset (``--windows``, spread evenly): the truth's rollout, its fallback steps,
and the largest absolute error of its window against the data's, for rollouts with and without
a fallback. ``--burn-in m`` adds the same replay begun ``m`` steps before the window (from the
``before`` of the same episode's window that starts ``m`` steps earlier; windows that start
earlier than ``m`` are left out), so that the window's first re-plan is warm-started by the
replay's own previous plan, as the episode's was. ::

    python research/closed_loop_fallbacks.py --dataset data/intersection4.npz --windows 128 [--burn-in 3]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from bayes_inverse.envs import BatchedSimulation
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.envs.scenarios import make_scenario
from result_output import emit


def truth_rollouts(data: WindowDataset, windows: int, burn_in: int = 0, batch: int = 128) -> dict:
    """The truth's closed-loop replays of ``windows`` windows of ``data`` (evenly spread rows):
    ``burn_in + W`` steps of the episodes' own simulation (``BatchedSimulation`` with no external
    player; with ``burn_in = 0`` that is ``rollout_window``) from the ``before`` of the same
    episode's window ``burn_in`` steps earlier (windows without one are left out), its last ``W``
    steps observed. Per replay, the largest absolute error of its window against the data's,
    summarized over the replays with and without a failed re-plan."""
    sc = make_scenario(data.config["scenario"])
    sc.check_config(data.config, what="dataset")
    row_of = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(data.episode, data.start))}
    rows = np.unique(np.round(np.linspace(0, len(data) - 1, windows)).astype(np.int64))
    pairs = [(r, row_of.get((int(data.episode[r]), int(data.start[r]) - burn_in))) for r in rows]
    pairs = np.array([(r, q) for r, q in pairs if q is not None], dtype=np.int64).reshape(-1, 2)
    W = sc.window
    err, fallbacks = np.empty(len(pairs)), np.empty(len(pairs), dtype=np.int64)
    t0 = time.perf_counter()
    for lo in range(0, len(pairs), batch):
        r, q = pairs[lo : lo + batch, 0], pairs[lo : lo + batch, 1]
        with torch.no_grad():
            sim = BatchedSimulation(sc, len(r), external=())
            sim.reset(None, x0=torch.as_tensor(data.before[q]), theta=torch.as_tensor(data.theta[r]))
            for _ in range(burn_in + W):
                sim.step({})
            y = sc.observe(sim.states[:, burn_in + 1 : burn_in + W + 1])
        err[lo : lo + len(r)] = np.abs(np.asarray(y) - data.windows[r]).reshape(len(r), -1).max(1)
        fallbacks[lo : lo + len(r)] = sim.fallbacks.numpy()
    seconds = time.perf_counter() - t0
    fb = fallbacks > 0

    def summary(m):
        e = err[m]
        return {"windows": int(m.sum()), "median_max_error": float(np.median(e)) if len(e) else None,
                "max_error": float(e.max()) if len(e) else None,
                "share_within_1e-3": float((e < 1e-3).mean()) if len(e) else None}

    return {"scenario": sc.name, "burn_in": burn_in, "windows": len(pairs), "seconds": seconds,
            "rollouts_per_second": len(pairs) / seconds, "with_fallback_percent": float(100 * fb.mean()) if len(fb) else 0.0,
            "fallback_steps_mean_where_any": float(fallbacks[fb].mean()) if fb.any() else 0.0,
            "without_fallback": summary(~fb), "with_fallback": summary(fb)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--windows", type=int, default=128)
    ap.add_argument("--batch", type=int, default=128, help="rollouts per batched call")
    ap.add_argument("--burn-in", type=int, default=0, help="also replay from this many steps before each window (0: not)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    data = WindowDataset.load(args.dataset)
    out = {"dataset": args.dataset, **truth_rollouts(data, args.windows, batch=args.batch)}
    if args.burn_in > 0:
        out["begun_early"] = truth_rollouts(data, args.windows, args.burn_in, args.batch)
    emit(out, args.out)


if __name__ == "__main__":
    main()
