"""Experiment (issue: inference quality): a sleep phase on whole simulated episodes.

The sleep phase (``forward_kl --objective sleep``) pairs each prior draw ``theta`` with the start
state of a *random* training window and predicts the window from there. In that joint the start
state says nothing about ``theta``. In the data it says a lot: it is where the humans' own play
toward their goals has brought them. So an encoder calibrated on the sleep phase's joint need
not be calibrated on the data. ``calibration_noisy_reference.py`` finds that even the exact
posterior under the true prior under-covers on the data's noisy windows, while it is
calibrated on windows whose truth is drawn afresh for their start states.

This script draws the sleep phase's joint the way the data were made
(``sleep_simulations.simulate_episodes``, as ``forward_kl --sleep-episodes``). Each of ``--episodes``
episodes gets a prior draw ``theta``, initial states for it, and the scenario's own closed-loop
play (``BatchedSimulation``, as ``datasets.generate_episodes``). The episodes are sliced into
windows, each with its own start state. A fresh encoder is trained on those windows with
``train_encoder`` and the model's noise; decoder, prior and observation model stay the model's.
With ``--baseline-simulations`` (the model's kept sleep simulations) a second fresh encoder is
trained with the same settings on them, for comparison. Both are written to ``--out``. Rate
them with ``calibration_noisy_windows.py``, which needs no solve. ``--true-prior`` (diagnosis
only) draws the episodes' truths from the scenario's true prior instead: the data's own
process, so that encoder shows what the model's prior costs. ::

    python research/episode_sleep.py --dataset data/intersection.npz \\
        --model inference/checkpoints/intersection_eb_closed_loop_from_box.pt --episodes 1000 \\
        --baseline-simulations runs/cl_scratch2/sims_s0.npz runs/cl_scratch2/sims_s1.npz --out runs/episode_sleep
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset, generate_episodes, slice_windows
from bayes_inverse.inference.checkpoints import load_model, save_model
from bayes_inverse.inference.training.forward_kl import ForwardKLConfig, train_encoder, with_encoder
from bayes_inverse.inference.training.sleep_simulations import (
    load_episode_simulations,
    load_simulations,
    save_episode_simulations,
    simulate_episodes,
    windows_as_simulations,
)


@torch.no_grad()
def true_prior_episodes(model, episodes: int, seed: int) -> tuple[WindowDataset, dict, dict]:
    """The oracle's joint, for diagnosis only: the data's own process (``generate_episodes``, the
    scenario's true prior) sliced into windows, each row's latent the one that decodes to its
    truth (``latent_of``; an identity or flow decoder). An encoder trained on it is the best an
    encoder of this observation noise can do on the data when the prior is right."""
    sc = model.scenario
    t0 = time.perf_counter()
    states, theta, modes, fb = generate_episodes(sc, episodes, seed, progress=False)
    # the true prior's tails can reach past the model's box, where no latent decodes: those episodes are left out
    hidden = torch.as_tensor(np.asarray(sc.hidden(theta)), dtype=model.box_low.dtype)
    inside = ((hidden > model.box_low) & (hidden < model.box_high)).all(-1).numpy()
    states, theta, modes = states[inside], theta[inside], modes[inside]
    data = slice_windows(sc, states, theta, modes, int(inside.sum()))
    z = model.latent_of(torch.as_tensor(np.asarray(sc.hidden(data.theta)), dtype=model.box_low.dtype))
    sims = windows_as_simulations(model, data, z)
    summary = {"episodes": int(inside.sum()), "outside_the_box": int((~inside).sum()), "windows": len(data),
               "seconds": time.perf_counter() - t0, "prior": "true",
               "fallback_steps": int(fb.sum()), "episodes_with_fallbacks": int((fb > 0).sum()), "seed": seed}
    return data, sims, summary


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True, help="the dataset the model was fitted to (for the baseline's rows)")
    ap.add_argument("--model", required=True, help="the model whose decoder, prior and observation model are kept")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=101, help="the episodes' seed; the encoders train under seed + 1")
    ap.add_argument("--epochs", type=int, nargs="+", default=[40],
                    help="one fresh episode encoder per count (episode_encoder.pt, or episode_encoder_e<N>.pt for several); "
                         "the baseline trains for the first")
    ap.add_argument("--baseline-simulations", nargs="*", default=None, help="the model's kept window simulations")
    ap.add_argument("--true-prior", action="store_true",
                    help="diagnosis: the episodes' truths from the scenario's true prior (the data's process), not the model's")
    ap.add_argument("--save-episodes", default=None, metavar="PATH",
                    help="keep the simulated episodes (sleep_simulations.save_episode_simulations), to pool shards later")
    ap.add_argument("--simulate-only", action="store_true", help="with --save-episodes: stop after simulating")
    ap.add_argument("--episodes-from", nargs="+", default=None, metavar="PATH",
                    help="train on these kept episode shards (each its own --seed) instead of simulating")
    ap.add_argument("--keep-best", action="store_true",
                    help="keep each encoder at its epoch of lowest validation loss (ForwardKLConfig.keep_best)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if args.simulate_only and not args.save_episodes:
        ap.error("--simulate-only needs --save-episodes")
    if args.episodes_from and (args.save_episodes or args.true_prior):
        ap.error("--episodes-from trains on kept episodes: it takes neither --save-episodes nor --true-prior")
    if args.episodes < 10:
        ap.error(f"--episodes must be >= 10 (a tenth is held out), got {args.episodes}")
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = load_model(args.model)
    data = WindowDataset.load(args.dataset)
    model.scenario.check_config(data.config, what=f"dataset {args.dataset}")
    if min(args.epochs) < 1:
        ap.error(f"--epochs must be >= 1, got {args.epochs}")
    cfg = ForwardKLConfig(objective="sleep", epochs=args.epochs[0], keep_best=args.keep_best)
    record = {"model": args.model, "dataset": args.dataset, "epochs": args.epochs}

    if args.episodes_from:
        windows, sims, record["episodes"] = load_episode_simulations(args.episodes_from, model)
        if args.seed in record["episodes"]["seeds"]:
            ap.error(f"--seed {args.seed} is a shard's: the training's noise would repeat that shard's draws")
    elif args.true_prior:
        windows, sims, record["episodes"] = true_prior_episodes(model, args.episodes, args.seed)
        if args.save_episodes:
            save_episode_simulations(args.save_episodes, windows, sims, model, args.seed, record["episodes"])
    else:
        episode_seed, latent_seed = (int(v) for v in np.random.SeedSequence([args.seed, 1]).generate_state(2))
        windows, sims, record["episodes"] = simulate_episodes(model, args.episodes, episode_seed,
                                                              torch.Generator().manual_seed(latent_seed))
        record["episodes"]["seed"] = args.seed
        if args.save_episodes:
            save_episode_simulations(args.save_episodes, windows, sims, model, args.seed, record["episodes"])
    if args.simulate_only:
        print(json.dumps(record["episodes"], indent=1))
        return
    for epochs in args.epochs:  # a fresh encoder per count, on the same episodes
        enc = with_encoder(model, fresh=True)
        rec = train_encoder(enc, windows, dataclasses.replace(cfg, epochs=epochs),
                            generator=torch.Generator().manual_seed(args.seed + 1), simulations=sims)
        name = "episode_encoder" if len(args.epochs) == 1 else f"episode_encoder_e{epochs}"
        record[name] = {"epochs": epochs, "seconds": rec["seconds"], "last": rec["history"][-1],
                        "best_epoch": rec.get("best_epoch"), "history": rec["history"]}
        save_model(enc, out / f"{name}.pt", extra={"episode_sleep": record["episodes"]})

    if args.baseline_simulations:
        train, _ = data.split()
        base = load_simulations(args.baseline_simulations, model, train)
        enc = with_encoder(model, fresh=True)
        rec = train_encoder(enc, train, cfg, generator=torch.Generator().manual_seed(args.seed + 1), simulations=base)
        record["window_encoder"] = {"simulations": args.baseline_simulations, "converged": int(base["converged"].sum()),
                                    "seconds": rec["seconds"], "last": rec["history"][-1]}
        save_model(enc, out / "window_encoder.pt")
    (out / "record.json").write_text(json.dumps(record, indent=1))
    print(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
