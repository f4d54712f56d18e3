"""Where the MLE's time goes within one call: inner-solve iterations and forward / backward
time per gradient step.

Stands in for closed-loop R-MLE: the last ``--episodes`` episodes of a window dataset, each
call the next window of its episode (from step ``--start``), estimates from uniform guesses
carried from call to call, the inner solve of each step warm-started from the previous step's
solution and the first step of a call from the previous call's last solution
(``--first-warm``: ``shifted`` one stage, as the agents do; ``unshifted``; ``controls``: the
shifted controls with cold slacks and multipliers). The MLE is the project's
(``MLEstimator._update``, re-run here step by step to time it). Prints the mean iterations per
step index and the median forward (solve) and backward (implicit gradient) times of the first
and the later steps; the last line is one JSON object.

    python research/mle_steps.py --dataset data/intersection.npz [--calls 6] [--first-warm shifted]

``--bucket-rows 0`` times the backward with one bordered system padded to the batch's largest
strongly active count (the backward before ``implicit.BUCKET_ROWS``); ``N > 0`` sets buckets
of ``N`` rows.
"""
from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.envs.scenarios import make_scenario
from bayes_inverse.inference.mle import MLEstimator
from bayes_inverse.solver import WarmStart, implicit, shift_warm_start

from bayes_inverse.cli import non_negative_int, positive_int


def first_warm_start(game, previous, kind: str):
    if previous is None:
        return None
    if kind == "shifted":
        return shift_warm_start(game, previous)
    if kind == "unshifted":
        return previous.warm_start()
    w = shift_warm_start(game, previous)
    return WarmStart(w.U, None, None, None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="data/intersection.npz")
    ap.add_argument("--episodes", type=positive_int, default=64)
    ap.add_argument("--calls", type=positive_int, default=6)
    ap.add_argument("--start", type=non_negative_int, default=10)
    ap.add_argument("--horizon", type=positive_int, default=20, help="prediction game horizon (the agents': the VAE's, 20)")
    ap.add_argument("--first-warm", choices=("shifted", "unshifted", "controls"), default="shifted")
    ap.add_argument("--threads", type=positive_int, default=1)
    ap.add_argument("--compile", action="store_true", help="inner solves with SolverOptions(compile=True)")
    ap.add_argument("--bucket-rows", type=non_negative_int, default=None,
                    help="implicit.BUCKET_ROWS for the backward (0: one system for the whole batch; default: the library's)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.bucket_rows is not None:
        implicit.BUCKET_ROWS = args.bucket_rows
    data = WindowDataset.load(args.dataset)
    sc = make_scenario(data.config["scenario"])
    mle = MLEstimator(sc, prediction_horizon=args.horizon)
    if args.compile:
        mle.solver_options = mle.solver_options.replace(compile=True)
    eps = np.unique(data.episode)[-args.episodes:]
    rows = np.stack([np.nonzero((data.episode == e) & (data.start >= args.start))[0][: args.calls] for e in eps])
    est = mle.uniform_guess(len(eps), torch.Generator().manual_seed(0))
    cfg = mle.config
    iters = np.zeros((args.calls, cfg.steps))
    times = {"first": ([], []), "later": ([], [])}
    previous = None
    for c in range(args.calls):
        r = rows[:, c]
        win, before = torch.as_tensor(data.windows[r]), torch.as_tensor(data.before[r])
        known = sc.known_parameters(torch.as_tensor(data.theta[r]))
        sol = first_warm_start(mle.game, previous, args.first_warm)
        e_cur = mle.clamp(est.double())
        for k in range(cfg.steps):
            e = e_cur.clone().requires_grad_()
            t0 = time.perf_counter()
            loss, sol = mle.loss(e, win, before, known, warm_start=sol)
            t1 = time.perf_counter()
            (grad,) = torch.autograd.grad(loss.sum(), e)
            t2 = time.perf_counter()
            part = times["first" if k == 0 else "later"]
            part[0].append(t1 - t0)
            part[1].append(t2 - t1)
            iters[c, k] = float(sol.iterations.double().mean())
            grad = torch.where(sol.converged[:, None] & torch.isfinite(grad), grad, torch.zeros_like(grad))
            e_cur = mle.clamp(e_cur - cfg.lr * grad.clamp(-cfg.grad_clip, cfg.grad_clip))
        previous, est = sol, e_cur
    ms = {k: {"forward": 1e3 * float(np.median(f)), "backward": 1e3 * float(np.median(b))} for k, (f, b) in times.items()}
    print("mean iterations per step index:", np.round(iters.mean(0), 2).tolist())
    print(f"first step: forward {ms['first']['forward']:.1f} ms, backward {ms['first']['backward']:.1f} ms; "
          f"later steps: forward {ms['later']['forward']:.1f} ms, backward {ms['later']['backward']:.1f} ms (B = {len(eps)})")
    print(json.dumps({"machine": platform.processor() or platform.machine(), "torch": torch.__version__, "threads": args.threads,
                      "compile": args.compile, "bucket_rows": implicit.BUCKET_ROWS,
                      "batch": len(eps), "calls": args.calls, "first_warm": args.first_warm,
                      "iterations_per_step": iters.mean(0).tolist(), "ms": ms}))


if __name__ == "__main__":
    main()
