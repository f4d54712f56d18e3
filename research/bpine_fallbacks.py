"""Experiment (issue: inference quality): where B-PinE's robot plan fails and it brakes.

B-PinE plans against its posterior clustered by k-means (k = 2) into a two-hypothesis game
whose robot plan is shared by both hypotheses and must keep clear of the humans of each
(``agents/planners.py``, ``solver/multi_hypothesis.py``). A step whose solve does not converge
is a robot fallback (the brake), counted by the study as ``robot fallback steps``. This script
replays B-PinE on some trials of a study, once per model checkpoint, records every step's solve
status and belief, and splits the failures by the lighter cluster's weight and by the distance
between the two cluster centres, to say which beliefs make the game hard. ::

    python research/bpine_fallbacks.py --run runs/<study> --top 40 \\
        --models inference/checkpoints/intersection4_eb_closed_loop.pt runs/round6_encoder.pt

``--run`` names a study's folder (``evaluate.py --out``): its scenario, profile and seed are
used, and its top ``--top`` trials by B-PinE's recorded fallbacks (summed over the models'
runs given by ``--runs``, default the one run) are replayed; ``--trials`` names trials
instead. With the run's own model, the replayed fallbacks equal the run's records on those
trials (a trial's play does not depend on the others of its batch), which the output checks.
"""
from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.agents.planners import BayesPinE
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv
from bayes_inverse.evaluation.harness import TrialSpec, load_records
from bayes_inverse.evaluation.profiles import get_profile
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.solver.result import Status
from result_output import emit

#: edges of the lighter cluster's weight bins
WEIGHT_EDGES = (0.0, 0.005, 0.01, 0.02, 0.05, 0.5 + 1e-9)


def replay(spec: TrialSpec, model_path: str, trials: list[int]) -> dict:
    """B-PinE with the model at ``model_path`` on ``trials`` of ``spec``'s study, in one batch:
    per step ``(n, steps)`` the solve status, the lighter cluster's weight and the centres' distance."""
    profile = get_profile(spec.profile)
    env = BayesInverseVectorEnv(num_envs=len(trials), scenario=profile.scenario(spec.scenario), **profile.env_kwargs())
    sc = env.scenario
    agent = BayesPinE(sc, model=load_model(model_path, sc), seed=spec.seed, **profile.agent_kwargs(spec.scenario))
    draws = [spec.episodes(sc, t, 1) for t in trials]  # each trial's own draw, as the study's
    x0, theta, modes = (np.concatenate([d[j] for d in draws]) for j in range(3))
    obs, info = env.reset(seed=spec.trial_seed(trials[0]), options={"x0": x0, "theta": theta, "modes": modes})
    agent.reset(obs, info, seeds=[spec.agent_seed(t) for t in trials])
    status, light, sep = [], [], []
    for _ in range(sc.episode_steps):
        obs, _, _, _, info = env.step(agent.act(obs, info))
        status.append(agent.last_solution.status.numpy().copy())
        centres, weights = agent.last_step["belief_centers"], agent.last_step["belief_weights"]
        light.append(weights.min(-1))
        sep.append(np.linalg.norm(centres[:, 0] - centres[:, -1], axis=-1))
    return {"status": np.stack(status, 1), "light": np.stack(light, 1), "sep": np.stack(sep, 1)}


def summarize(r: dict, from_step: int) -> dict:
    failed = r["status"] >= Status.MAX_ITERATIONS
    late = np.s_[:, from_step:]
    f, w, d = failed[late], r["light"][late], r["sep"][late]
    bins = []
    for lo, hi in itertools.pairwise(WEIGHT_EDGES):
        m = (w >= lo) & (w < hi)
        bins.append({"lighter_weight": [lo, min(hi, 0.5)], "steps": int(m.sum()),
                     "failure_rate": float(f[m].mean()) if m.any() else None,
                     "centre_distance_median": float(np.median(d[m])) if m.any() else None})
    return {"fallback_steps": int(failed.sum()), "per_trial": failed.sum(1).tolist(),
            "fallbacks_by_step": np.bincount(np.nonzero(failed)[1], minlength=failed.shape[1]).tolist(),
            "status_counts": {s.name: int((r["status"] == s).sum()) for s in Status},
            f"from_step_{from_step}": {"steps": int(f.size), "lighter_below_0.05_share": float((w < 0.05).mean()),
                                       "failure_rate": float(f.mean()), "by_lighter_weight": bins}}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a study's folder: its config (scenario, profile, seed) and B-PinE records")
    ap.add_argument("--runs", nargs="*", default=None, help="study folders whose B-PinE fallbacks pick the trials (default: --run)")
    ap.add_argument("--models", nargs="+", required=True, help="VAE checkpoints to replay B-PinE with")
    ap.add_argument("--top", type=int, default=40, help="replay the trials with the most recorded fallbacks")
    ap.add_argument("--trials", type=int, nargs="*", default=None, help="replay these trials instead")
    ap.add_argument("--from-step", type=int, default=30, help="split failures by belief from this step on")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    run = Path(args.run)
    cfg = json.loads((run / "config.json").read_text())
    spec = TrialSpec(cfg["scenario"], "B-PinE", cfg["trials"], seed=cfg["seed"], profile=cfg.get("profile", "default"))
    recorded = {}
    for folder in [run] + [Path(p) for p in (args.runs or [])]:
        recs = load_records(folder / "B-PinE")
        recorded[str(folder)] = {r["trial"]: r["robot_fallback_steps"] for r in recs}
    if args.trials:
        trials = sorted(set(args.trials))
    else:
        if args.top < 1:
            ap.error(f"--top must be >= 1, got {args.top}")
        total = {t: sum(rec.get(t, 0) for rec in recorded.values()) for t in recorded[str(run)]}
        trials = sorted(sorted(total, key=lambda t: (-total[t], t))[:args.top])
    bad = [t for t in trials if not 0 <= t < spec.trials]
    if bad:
        ap.error(f"trials must lie in [0, {spec.trials}), got {bad}")
    out = {"run": str(run), "trials": trials,
           "recorded_fallback_steps": {k: sum(rec.get(t, 0) for t in trials) for k, rec in recorded.items()}, "models": {}}
    for path in args.models:
        t0 = time.perf_counter()
        out["models"][path] = {**summarize(replay(spec, path, trials), args.from_step), "seconds": time.perf_counter() - t0}
    emit(out, args.out)


if __name__ == "__main__":
    main()
