"""Simulation-based calibration of a sleep-phase encoder: its posteriors on the model's own windows.

``forward_kl --objective sleep`` fits ``q(z | y)`` to draws of the model's joint. On fresh draws
of that joint (``theta`` from the model's prior, the window its prediction plus its observation
noise) an encoder that is the model's exact posterior covers the truth with its ``a``-highest-
density region a share ``a`` of the time, whatever the data. So this separates the encoder's
error from the model's: coverage near nominal here and off on the data's windows
(``calibration_noisy_windows.py``) says the generative model, not the encoder, is what is off.
The draws are kept simulations (``forward_kl --save-simulations``), the first ``--draws`` of
their pooled order: the rows ``forward_kl`` held out for its validation loss when they are at
most ``val_share`` of the pool (checked) and the files are given in the training's
``--from-simulations`` order (not checked). The encoders here were chosen by the loss on those
same held-out rows, so the figures are slightly optimistic for the chosen one. No solve. ::

    python research/sleep_calibration.py --dataset data/intersection4.npz \\
        --simulations runs/eb4_sleep/sims_s1.npz runs/eb4_sleep/sims_s2.npz \\
        --models runs/eb4_sleep/k8_e150/model.pt runs/eb4_sleep/k4/model.pt
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.belief import Belief
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.quality.posterior_metrics import CALIBRATION_LEVELS, coverage, hdr_rank
from bayes_inverse.inference.training.forward_kl import _known, _noisy_windows, sleep_validation_rows
from bayes_inverse.inference.training.sleep_simulations import load_simulations
from result_output import emit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True, help="the dataset whose training split the simulations used")
    ap.add_argument("--simulations", nargs="+", required=True)
    ap.add_argument("--models", nargs="+", required=True, help="encoders of the model the simulations are of")
    ap.add_argument("--draws", type=int, default=600)
    ap.add_argument("--samples", type=int, default=1000, help="posterior draws per window")
    ap.add_argument("--seed", type=int, default=7, help="the noise's and the samples' seed")
    ap.add_argument("--val-share", type=float, default=0.1,
                    help="the training's --val-share: the draws must be within the rows it held out")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    train, _ = WindowDataset.load(args.dataset).split()
    result = {}
    for path in args.models:
        model = load_model(path)
        sims = load_simulations(args.simulations, model, train)
        ok = torch.nonzero(sims["converged"])[:, 0]
        held_out = sleep_validation_rows(len(ok), args.val_share)
        if args.draws > held_out:
            ap.error(f"--draws {args.draws} is more than the {held_out} simulations the training held out")
        ok = ok[: args.draws]
        z, mean, rows = sims["z"][ok], sims["mean"][ok], sims["rows"][ok]
        g = torch.Generator().manual_seed(args.seed)
        y = _noisy_windows(model, mean, g)
        before, known = _known(model, train, rows)
        with torch.no_grad():
            post = Belief(model, args.samples).posterior_samples(y, generator=g, before=before, theta_known=known).double()
            truth = model.decode(z).double()
        cov = coverage(hdr_rank(post, truth), np.ones(len(ok), dtype=bool), CALIBRATION_LEVELS)
        result[path] = {"draws": len(ok), "coverage_50": cov["0.50"], "coverage_90": cov["0.90"], "coverage": cov,
                        "mean_error": float((post.mean(1) - truth).norm(dim=-1).mean())}
    emit({"dataset": args.dataset, "simulations": args.simulations, "seed": args.seed, "models": result}, args.out)


if __name__ == "__main__":
    main()
