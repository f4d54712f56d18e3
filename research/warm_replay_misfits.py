"""Experiment (issue: inference quality): are the windows that the closed-loop model misfits at the
truth (the report's group "the model misfits the window at the truth", ``inference/truth_fit.py``)
a matter of the rollout's cold start?

The data's episodes re-plan every step warm-started by the last plan; the closed-loop prediction
(``rollout_window``) starts its first re-plan cold at the window's start state. Per listed
window (``--cases episode:start,...``), at the true parameters: the misfit ``m`` (squared
normalized residuals over the model's likelihood variance) of

- the episode replayed warm from its own start (the dataset's episodes regenerated with the
  generation's ``--seed`` and ``--episodes``; the replay is checked against the dataset's start
  states), which is the data's own process;
- cold rollouts begun ``j`` steps before the window (``--burn-in``; ``j = 0`` is the model's
  prediction), from the replay's state there, the window observed in their last ``W`` steps.

One batched simulation for the replays and one for all cold rollouts. ::

    python research/warm_replay_misfits.py --model inference/checkpoints/intersection4_eb_closed_loop.pt \\
        --dataset data/intersection4.npz --cases 120:27,126:31,127:33
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from bayes_inverse.envs import BatchedSimulation
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.checkpoints import load_model
from result_output import emit


def parse_cases(text: str) -> list[tuple[int, int]]:
    try:
        cases = [tuple(int(v) for v in c.split(":")) for c in text.split(",") if c]
    except ValueError:
        cases = []
    if not cases or any(len(c) != 2 or min(c) < 0 for c in cases):
        raise SystemExit(f"--cases must be episode:start pairs of non-negative integers, comma-separated, got {text!r}")
    return cases


def warm_replay_misfits(model, data: WindowDataset, cases: list[tuple[int, int]], seed: int, episodes: int,
                        burn_in: tuple[int, ...]) -> dict:
    sc = model.scenario
    row_of = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(data.episode, data.start))}
    missing = [c for c in cases if c not in row_of]
    if missing:
        raise SystemExit(f"these episode:start windows are not in the dataset: {missing}")
    x0, theta, modes = sc.sample_episodes(np.random.default_rng(seed), episodes)
    eps = sorted({e for e, _ in cases})
    W, s2 = sc.window, model.config.likelihood_variance

    def misfit(states, row):
        pred = sc.observe(states)
        y = torch.as_tensor(data.windows[row]).to(pred.dtype)
        return float(((model.normalize(pred) - model.normalize(y)) ** 2).sum() / s2)

    with torch.no_grad():
        sim = BatchedSimulation(sc, len(eps), external=())
        sim.reset(None, x0=x0[eps], theta=theta[eps], modes=modes[eps])
        while not sim.done:
            sim.step({})
        warm, warm_fallbacks = sim.states.clone(), sim.fallbacks.tolist()
        rows_ep = [np.flatnonzero(data.episode == e) for e in eps]
        replay_error = max(float(np.abs(warm[i, data.start[r]].numpy() - data.before[r]).max()) for i, r in enumerate(rows_ep))
        units = [(c, j) for c, (e, k) in enumerate(cases) for j in burn_in if k - j >= 0]
        sim = BatchedSimulation(sc, len(units), external=())
        sim.reset(None, x0=torch.stack([warm[eps.index(cases[c][0]), cases[c][1] - j] for c, j in units]).numpy(),
                  theta=np.stack([theta[cases[c][0]] for c, _ in units]))
        for _ in range(W + max(burn_in)):
            sim.step({})
        cold = sim.states
    out = [{"episode": e, "start": k, "warm_replay": misfit(warm[eps.index(e), k + 1 : k + W + 1], row_of[(e, k)])}
           for e, k in cases]
    for u, (c, j) in enumerate(units):
        e, k = cases[c]
        out[c][f"cold_begun_{j}_early"] = misfit(cold[u, j + 1 : j + W + 1], row_of[(e, k)])
    return {"scenario": sc.name, "likelihood_variance": s2, "replay_max_state_error": replay_error,
            "replay_fallback_steps": dict(zip(map(str, eps), warm_fallbacks)), "windows": out}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--cases", required=True, help="episode:start pairs, comma-separated")
    ap.add_argument("--seed", type=int, default=0, help="the dataset's generation seed")
    ap.add_argument("--episodes", type=int, default=None, help="the generation's episodes (default: the dataset's)")
    ap.add_argument("--burn-in", default="0,1,2,3,5,8", help="steps early of the cold rollouts, comma-separated")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    data = WindowDataset.load(args.dataset)
    model = load_model(args.model)
    model.scenario.check_config(data.config, what="dataset")
    burn_in = tuple(sorted({int(v) for v in args.burn_in.split(",")}))
    episodes = int(data.episode.max()) + 1 if args.episodes is None else args.episodes
    emit({"model": args.model, "dataset": args.dataset, "seed": args.seed, "episodes": episodes,
          **warm_replay_misfits(model, data, parse_cases(args.cases), args.seed, episodes, burn_in)}, args.out)


if __name__ == "__main__":
    main()
