"""The gradient MLE against the Gauss-Newton (Levenberg-Marquardt) MLE (issue 55, item 2).

Two measurements, both with one torch thread:

- ``windows``: open-loop windows of the MLE's own prediction game at the true parameters
  (noise free, so the exact minimizer is the truth with misfit 0), B instances from uniform
  guesses in the box: misfit and parameter error after one call of each estimator, and its
  time.
- ``closed_loop``: the R-MLE agent in B closed-loop episodes of the native vector env (the
  robot plans with the estimate, the humans play the truth), once per estimator on the same
  episodes and guesses: the seconds per simulated step of the agent's ``act`` (median over the
  steps after the first window), and the misfit of the estimate each call returns, on the
  same windows where both agents saw the same ones (the first call) and over the episode.

    .venv/bin/python research/mle_estimators.py --batch 32
    .venv/bin/python research/mle_estimators.py --scenario highway --batch 32
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch
from bayes_inverse.agents import make
from bayes_inverse.agents.settings import PlannerSettings
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv
from bayes_inverse.inference.mle import MLEConfig, MLEstimator
from bayes_inverse.solver import solve

ESTIMATORS = {"gradient": {}, "gauss-newton": {"method": "gauss-newton"}, "gauss-newton-3": {"method": "gauss-newton", "gn_steps": 3}}


def open_loop_windows(scenario, batch: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    x0 = torch.as_tensor(scenario.sample_initial_states(rng, batch))
    theta = torch.as_tensor(scenario.sample_parameters(rng, batch)[0])
    sol = solve(scenario.game, x0, theta)
    windows = scenario.observe(sol.states[:, 1:scenario.window + 1]).detach()
    hid = list(scenario.hidden_indices)
    out = {}
    for name, kw in ESTIMATORS.items():
        mle = MLEstimator(scenario, MLEConfig(**kw))
        guess = mle.uniform_guess(batch, torch.Generator().manual_seed(seed + 1))
        mle.update(guess, windows, x0, theta)  # warm-up (caches)
        t = time.perf_counter()
        est, loss, res = mle.update(guess, windows, x0, theta)
        wall = time.perf_counter() - t
        err = (est - theta[:, hid]).abs().amax(-1)
        out[name] = {"seconds": wall, "misfit_median": float(loss.median()), "misfit_mean": float(loss.mean()),
                     "misfit_p90": float(loss.quantile(0.9)), "param_error_median": float(err.median()),
                     "param_error_p90": float(err.quantile(0.9)), "converged": int(res.converged.sum())}
    return out


def closed_loop(scenario, batch: int, seed: int) -> dict:
    out = {}
    for name, kw in ESTIMATORS.items():
        settings = PlannerSettings(mle=tuple(kw.items()))
        agent = make("R-MLE", scenario, settings=settings)
        env = BayesInverseVectorEnv(num_envs=batch, scenario=scenario, terminate_on_contact=False, oracle=True)
        obs, info = env.reset(seed=seed)
        agent.reset(obs, info, seeds=list(range(seed, seed + batch)))
        times, misfits, dist = [], [], []
        for _ in range(scenario.episode_steps):
            t0 = time.perf_counter()
            u = agent.act(obs, info)
            dt = time.perf_counter() - t0
            if "estimates" in agent.last_step:
                times.append(dt)
                p = agent.parse(obs)
                loss, _ = agent.mle.loss(torch.as_tensor(agent.last_step["estimates"]), p["window"], p["before"],
                                         agent.known(p))
                misfits.append(loss.detach().numpy())
            obs, r, term, trunc, info = env.step(u)
            dist.append(np.asarray(info["min_distance"]))
        m = np.stack(misfits)
        out[name] = {"seconds_per_step_median": statistics.median(times), "steps_timed": len(times),
                     "misfit_first_call_median": float(np.median(m[0])), "misfit_median": float(np.median(m)),
                     "misfit_mean": float(m.mean()), "misfit_p90": float(np.percentile(m, 90)),
                     "min_distance_median": float(np.median(dist[-1]))}
    for name in ESTIMATORS:
        out[name]["speedup_per_step"] = out["gradient"]["seconds_per_step_median"] / out[name]["seconds_per_step_median"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="intersection")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--windows-only", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    scenario = make_scenario(args.scenario)
    res = {"scenario": args.scenario, "batch": args.batch, "seed": args.seed}
    res["windows"] = open_loop_windows(scenario, args.batch, args.seed)
    print(json.dumps({"windows": res["windows"]}), flush=True)
    if not args.windows_only:
        res["closed_loop"] = closed_loop(scenario, args.batch, args.seed)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
