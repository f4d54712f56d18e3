"""Inference benchmark: VAE training speed, posterior sampling time, MLE step time.

- seconds per training epoch on a dataset (default: the full intersection dataset, generated
  if missing), estimated from ``--train-batches`` timed minibatches (cold and warm-started
  game solves) and scaled to the number of batches of one epoch;
- time to draw 1000 posterior samples for one window (median), and per window at a batch of
  64 windows;
- time per window of the importance-sampling refinement (``inference/refinement.py``, 128
  proposals, one game solve each; 16 with ``--quick``) at 1 and 16 windows;
- time of one MLE gradient step (one batched solve + implicit backward) at B = 1 and B = 64.

Uses the shipped checkpoint of the scenario when there is one, else an untrained VAE (timings
do not depend on the weights). The last line is one JSON object.

    python benchmarks/inference.py [--scenario intersection] [--model intersection_bounded] [--quick]
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import WindowDataset, generate_dataset
from bayes_inverse.inference import load_pretrained
from bayes_inverse.inference.belief import Belief
from bayes_inverse.inference.mle import MLEstimator
from bayes_inverse.inference.observation_model import prediction_game
from bayes_inverse.inference.refinement import RefinementConfig, refine_posterior
from bayes_inverse.inference.training.train import WarmStartCache, dataset_tensors, feature_statistics
from bayes_inverse.inference.vae import StructuredVAE
from timing import median_time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="intersection")
    ap.add_argument("--dataset", default=None, help="default data/<scenario>.npz (generated if missing)")
    ap.add_argument("--train-batches", type=int, default=12)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--model", default=None, help="a shipped checkpoint's name (default: the scenario's)")
    args = ap.parse_args()
    sc = make_scenario(args.scenario)
    path = Path(args.dataset if args.dataset is not None else f"data/{args.scenario}.npz")
    if path.exists():
        data = WindowDataset.load(path, sc)
    else:
        data, _ = generate_dataset(sc, episodes=40 if args.quick else None, seed=0, progress=False)
        if not args.quick:
            data.save(path)
    train, _ = data.split()
    try:
        name = args.scenario if args.model is None else args.model
        model = load_pretrained(name, sc)
        weights = f"shipped {name}"
    except FileNotFoundError:
        mean, std = feature_statistics(train.windows)
        model = StructuredVAE(sc, None, mean, std)
        weights = "untrained"
    out = {"scenario": sc.name, "weights": weights, "train_windows": len(train)}

    # training: timed minibatches, cold then warm
    if model.config.prediction == "open_loop":  # a closed-loop model has no ELBO to time (forward only)
        model.train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        T = dataset_tensors(train)
        T["theta"] = sc.known_parameters(T["theta"])
        st = prediction_game(sc, model.config.prediction_horizon).structure  # the decoder's game
        nb = 3 if args.quick else args.train_batches
        batches = [torch.arange(i * 128, (i + 1) * 128) for i in range(nb)]
        K = model.games_per_window()  # games per window (posterior components x importance samples), as train does
        cache = WarmStartCache(nb * 128 * K, st)
        per = {}
        for phase in ("cold", "warm"):
            ts, its = [], []
            for idx in batches:
                t = time.perf_counter()
                games = (idx[:, None] * K + torch.arange(K)).reshape(-1)  # the cache rows of the batch's games
                terms = model.elbo(T["windows"][idx], T["before"][idx], T["theta"][idx], warm_start=cache.get(games) if phase == "warm" else None)
                opt.zero_grad()
                terms.loss.backward()
                opt.step()
                ts.append(time.perf_counter() - t)
                its.append(terms.solution.iterations.double().mean().item())
                cache.put(games, terms.solution)
            per[phase] = {"seconds_per_batch": statistics.median(ts), "mean_iterations": float(np.mean(its))}
        steps = math.ceil(len(train) / 128)
        out["training"] = {**per, "batches_per_epoch": steps, "epoch_seconds_cold": steps * per["cold"]["seconds_per_batch"],
                           "epoch_seconds_warm": steps * per["warm"]["seconds_per_batch"]}
        print(f"training: {per['cold']['seconds_per_batch'] * 1e3:.0f} ms/batch cold ({per['cold']['mean_iterations']:.1f} it), "
              f"{per['warm']['seconds_per_batch'] * 1e3:.0f} ms/batch warm ({per['warm']['mean_iterations']:.1f} it); "
              f"epoch ~{out['training']['epoch_seconds_warm']:.0f} s warm", flush=True)
    else:
        out["training"] = None
        print("training: none (closed-loop prediction: no ELBO; its encoder is fitted by forward_kl)", flush=True)

    # posterior sampling
    model.eval()
    belief = Belief(model, 1000)
    g = torch.Generator().manual_seed(0)
    one = torch.as_tensor(train.windows[:1], dtype=torch.float32)
    many = torch.as_tensor(train.windows[:64], dtype=torch.float32)
    ctx = lambda n: {"before": torch.as_tensor(train.before[:n]),  # noqa: E731 (for an encoder with encoder_context)
                     "theta_known": model.scenario.known_parameters(torch.as_tensor(train.theta[:n]))}
    c1, c64 = ctx(1), ctx(64)
    t1 = median_time(lambda: belief.posterior_samples(one, generator=g, **c1), 50)
    t64 = median_time(lambda: belief.posterior_samples(many, generator=g, **c64), 10)
    out["posterior_1000_samples_ms"] = {"one_window": 1e3 * t1, "per_window_at_64": 1e3 * t64 / 64}
    print(f"1000 posterior samples: {1e3 * t1:.2f} ms for one window, {1e3 * t64 / 64:.2f} ms per window at 64", flush=True)

    # importance-sampling refinement: one game solve per proposal
    cfg = RefinementConfig(proposals=16 if args.quick else 128)
    out["refinement_seconds_per_window"] = {"proposals": cfg.proposals}
    for B in (1, 16):
        w, before = torch.as_tensor(train.windows[:B]), torch.as_tensor(train.before[:B])
        known = sc.known_parameters(torch.as_tensor(train.theta[:B]))
        t = median_time(lambda: refine_posterior(model, w, before, known, cfg, generator=g), 1 if args.quick else 3)
        out["refinement_seconds_per_window"][str(B)] = t / B
        print(f"refined posterior ({cfg.proposals} proposals), {B} windows: {t / B:.3f} s per window", flush=True)

    # MLE step
    mle = MLEstimator(sc, prediction_horizon=model.config.prediction_horizon)  # as the MLE agents
    out["mle_step_ms"] = {}
    for B in (1, 64):
        idx = np.arange(B)
        w = torch.as_tensor(train.windows[idx])
        before = torch.as_tensor(train.before[idx])
        known = sc.known_parameters(torch.as_tensor(train.theta[idx]))
        est0 = mle.uniform_guess(B, g)
        _, _, sol = mle.update(est0, w, before, known, steps=1)
        t = median_time(lambda: mle.update(est0, w, before, known, steps=1, warm_start=sol), 5 if B > 1 else 10)
        out["mle_step_ms"][str(B)] = 1e3 * t
        print(f"MLE gradient step, B={B}: {1e3 * t:.1f} ms", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
