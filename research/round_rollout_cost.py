"""What a closed-loop fit's rollouts cost for one round's candidates against another's, on the
same episodes.

An empirical-Bayes round's time is its candidates' closed-loop rollouts (``rollout_window``:
``W`` re-plans per window, batched). Two rounds of a run over the same episodes can differ in
cost per episode although they roll out as many candidates: the candidates lie elsewhere. This
script takes the kept candidates of two rounds (``empirical_prior --save-candidates``; files of
one round are pooled, e.g. its two shards), the units (episodes) both hold, and rolls out each
round's candidates on those units' windows in the fit's batches, ``--repeats`` times, the
rounds' order alternating from one repeat to the next. Per round it reports:

- the wall time (median over the repeats) and the ratio of the second round's to the first's;
- the re-plans' solver iterations per rollout (summed over its ``W`` steps): mean, 90th
  percentile, max; and the calls' passes, which the batch's slowest instance sets: the sum over
  the calls and steps of the largest iteration count in the batch;
- the share of rollouts in which a re-plan failed (the players braked);
- the candidates' distance from the unit's truth in the hidden parameters (mean and median)
  and their spread (the mean over units of the candidates' std per coordinate).

    python research/round_rollout_cost.py --dataset data/intersection.npz \\
        --model runs/cl_full/model.pt \\
        --first runs/cl_full/round1_s0/round0.npz runs/cl_full/round1_s1/round0.npz \\
        --second runs/cl_full/round2_s0/round0.npz --units 40 [--out results/.../round_rollout_cost.json]
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.empirical_bayes.empirical_prior import fit_windows
from bayes_inverse.inference.empirical_bayes.prior_candidates import load_candidates
from result_output import emit


def candidates_by_unit(paths) -> dict[tuple, torch.Tensor]:
    """Each unit's (its window rows') candidate latents ``(S, latent)``, from one round's files."""
    units: dict[tuple, torch.Tensor] = {}
    for path in paths:
        c = load_candidates(path)
        for rows, z in zip(c["rows"], c["z"]):
            key = tuple(int(r) for r in rows)
            if key in units:
                raise SystemExit(f"{path}: unit {key} is in two of the round's files")
            units[key] = z
    return units


@torch.no_grad()
def rollout_cost(model, train: WindowDataset, keys: list[tuple], z: torch.Tensor, batch: int) -> dict:
    """Roll out candidates ``z (U, S, latent)`` of units ``keys`` on each unit's windows by the
    model's game layer (``model.predict``, as the fit's ``refinement.log_likelihood``), in calls
    of about ``batch`` rollouts. Returns the wall time, the per-rollout summed iterations, the
    passes (per call and step, the batch's largest count) and which rollouts had a failed re-plan."""
    sc = model.scenario
    U, S, _ = z.shape
    rows = np.array(keys)  # (U, Pw)
    Pw = rows.shape[1]
    theta_h = model.decode(z.to(model.box_low.dtype)).double()  # (U, S, h)
    theta_w = theta_h.repeat_interleave(Pw, 0)  # (U * Pw, S, h), window-major within a unit
    sub = train.subset(rows.reshape(-1))
    before = torch.as_tensor(sub.before, dtype=torch.float64)
    known = sc.known_parameters(torch.as_tensor(sub.theta, dtype=torch.float64))
    step = max(1, batch // S)
    iterations, failed, passes = [], [], 0
    t0 = time.perf_counter()
    for lo in range(0, U * Pw, step):
        sl = slice(lo, lo + step)
        n = theta_w[sl].shape[0]
        _, report = model.predict(theta_w[sl].reshape(n * S, -1), before[sl].repeat_interleave(S, 0),
                                  known[sl].repeat_interleave(S, 0))
        passes += int(report.step_iterations.max(0).values.sum())
        iterations.append(report.iterations)
        failed.append(report.fallback_steps > 0)
    seconds = time.perf_counter() - t0
    return {"seconds": seconds, "iterations": torch.cat(iterations).numpy(), "failed": torch.cat(failed).numpy(),
            "passes": passes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--model", required=True, help="a model of the run (its decoder and scenario)")
    ap.add_argument("--first", nargs="+", required=True, help="the first round's candidate files")
    ap.add_argument("--second", nargs="+", required=True, help="the second round's candidate files")
    ap.add_argument("--units", type=int, default=40, help="the first UNITS units both rounds hold (in the second's order)")
    ap.add_argument("--batch", type=int, default=4096, help="rollouts per call (the fit's --batch)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--min-start", type=int, default=0, help="the fits' --min-start")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.units < 1 or args.repeats < 1 or args.batch < 1:
        raise SystemExit(f"--units, --repeats and --batch must be >= 1, got {args.units}, {args.repeats}, {args.batch}")
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    if model.config.prediction not in ("closed_loop", "closed_loop_braking"):
        raise SystemExit(f"--model {args.model}: a closed-loop fit's model is needed, this one's prediction is "
                         f"{model.config.prediction!r}")
    sc = model.scenario
    train = fit_windows(WindowDataset.load(args.dataset).split()[0], args.min_start)
    rounds = {"first": candidates_by_unit(args.first), "second": candidates_by_unit(args.second)}
    keys = [k for k in rounds["second"] if k in rounds["first"]][: args.units]
    if not keys:
        raise SystemExit("the two rounds' files hold no unit in common")
    truth = torch.as_tensor(sc.hidden(train.theta[[k[0] for k in keys]]), dtype=torch.float64)  # (U, h)
    z = {name: torch.stack([units[k] for k in keys]) for name, units in rounds.items()}
    runs: dict[str, list[dict]] = {name: [] for name in rounds}
    for i in range(args.repeats):  # the rounds' order alternates: first, second; second, first; ...
        for name in (list(rounds) if i % 2 == 0 else list(rounds)[::-1]):
            runs[name].append(rollout_cost(model, train, keys, z[name], args.batch))
    result = {"dataset": args.dataset, "model": args.model, "first": args.first, "second": args.second,
              "units": len(keys), "candidates": int(z["first"].shape[1]), "windows_per_unit": len(keys[0]),
              "batch": args.batch, "repeats": args.repeats, "rounds": {}}
    for name in rounds:
        r = runs[name][-1]
        with torch.no_grad():
            theta = model.decode(z[name].to(model.box_low.dtype)).double()
        dist = (theta - truth[:, None]).norm(dim=-1)
        its = r["iterations"]
        result["rounds"][name] = {
            "seconds_median": statistics.median(x["seconds"] for x in runs[name]),
            "seconds": [x["seconds"] for x in runs[name]],
            "iterations_per_rollout": {"mean": float(its.mean()), "p90": float(np.percentile(its, 90)), "max": int(its.max())},
            "passes": r["passes"], "failed_share": float(r["failed"].mean()),
            "distance_from_truth": {"mean": float(dist.mean()), "median": float(dist.median())},
            "spread_per_coordinate": theta.std(1).mean(0).tolist()}
    result["seconds_ratio_second_to_first"] = (result["rounds"]["second"]["seconds_median"]
                                               / result["rounds"]["first"]["seconds_median"])
    emit(result, args.out)


if __name__ == "__main__":
    main()
