"""A short pilot of observation noise levels for the noise study (issue 56, item 3).

Each level S is a standard deviation in the z-scored feature units of the scenario's paper VAE
(``load_pretrained(scenario).feature_std``): the robot observes each of the humans' observed
features with noise of standard deviation ``S * feature_std`` in the scenario's units (its own
features exact), so every noisy feature has the same noise in the units the models work in,
and a model's scalar likelihood variance ``S**2`` matches it (the paper's models assume 0.5,
S = 0.71). GT, R-MLE and B-PinE run the same ``--trials`` trials (the paper's models, the
default profile). Printed per level and agent: the paired distance to GT's trial (Δd, median
and p10), the share of trials closer than 2r, the robot's cost minus GT's (median), and for
R-MLE the final estimate's error against the human's true goal (median, with the share of
trials whose estimate ends in the wrong mode). The levels of the study are chosen from it:
from "barely matters" to "the MLE breaks".

    .venv/bin/python research/noise_pilot.py --levels 0 0.1 0.3 0.7 --trials 48
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.evaluation.harness import TrialSpec, load_arrays, load_records, run_trials
from bayes_inverse.inference import load_pretrained

R = 0.08  # the intersection's vehicle radius


def level(scenario: str, s: float, trials: int, seed: int, agents, out: Path) -> dict:
    sc = make_scenario(scenario)
    noise = noise_of(sc, s)
    recs, seconds = {}, {}
    for agent in ("GT",) + tuple(a for a in agents if a != "GT"):
        t = time.perf_counter()
        recs[agent] = run_trials(TrialSpec(scenario, agent, trials, seed, chunk_size=trials, observation_noise=noise),
                                 out / f"s{s}", progress=False)
        seconds[agent] = time.perf_counter() - t
    gt = {r["trial"]: r for r in recs["GT"]}
    res = {}
    for agent, rs in recs.items():
        dd = np.array([r["min_distance"] - gt[r["trial"]]["min_distance"] for r in rs])
        dc = np.array([r["robot_cost"] - gt[r["trial"]]["robot_cost"] for r in rs])
        d = np.array([r["min_distance"] for r in rs])
        res[agent] = {"dd_median": float(np.median(dd)), "dd_p10": float(np.percentile(dd, 10)),
                      "below_2r_percent": float(100 * (d < 2 * R).mean()), "cost_minus_gt_median": float(np.median(dc)),
                      "seconds_per_trial": seconds[agent] / trials}
        if agent in ("R-MLE", "BP-MLE"):
            arr = load_arrays(out / f"s{s}" / agent)
            est = arr["estimates"][:, -1]  # (trials, h) the last step's estimate
            truth = np.array([r["hidden_parameters"] for r in load_records(out / f"s{s}" / agent)])
            res[agent]["estimate_error_median"] = float(np.median(np.linalg.norm(est - truth, axis=-1)))
            modes = np.array([r["mode"] for r in rs])
            res[agent]["wrong_mode_percent"] = float(100 * (_modes(sc, est) != modes).mean())
    return res


def noise_of(sc, s: float) -> tuple:
    """The environments' ``observation_noise`` (scenario units) of level ``s`` (z-scored units)."""
    if s == 0:
        return ()
    std = load_pretrained(sc.name).feature_std.double().numpy()
    return tuple(float(s * f) if c.player != sc.robot else 0.0 for f, c in zip(std, sc.observed))


def _modes(sc, est: np.ndarray) -> np.ndarray:
    theta = np.zeros((len(est), sc.game.param_dim))
    theta[:, list(sc.hidden_indices)] = est
    return np.asarray(sc.mode_of(theta))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="intersection")
    ap.add_argument("--levels", type=float, nargs="+", default=[0.0, 0.1, 0.3, 0.7])
    ap.add_argument("--trials", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--agents", nargs="+", default=["R-MLE", "B-PinE"])
    ap.add_argument("--json", default=None, help="also write the result here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    out = {"scenario": args.scenario, "trials": args.trials, "seed": args.seed, "levels": {}}
    with tempfile.TemporaryDirectory() as d:
        for s in args.levels:
            out["levels"][str(s)] = r = level(args.scenario, s, args.trials, args.seed, args.agents, Path(d))
            r["observation_noise"] = list(noise_of(make_scenario(args.scenario), s))
            print(json.dumps({"level": s, **r}), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
