"""Experiment (issue: inference quality): the shape of a VAE's learned prior and its latent use.

For each model: the decoded prior (``N(0, I)`` through the decoder, 20,000 draws, labelled by the
scenario's ``mode_of``) per mode, its weight, mean, standard deviation per hidden parameter and
principal standard deviations (the square roots of its covariance's eigenvalues: a mode whose
smaller one is near zero lies on a curve), beside the true prior's; and the encoder's mean KL per
latent dimension and the spread of its posterior means over held-out windows (a dimension
with KL near zero is unused). No game is solved; seconds.

    python research/prior_shape.py --dataset data/intersection.npz --models inference/checkpoints/intersection_bounded.pt runs/vae_flow/model.pt
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.vae import gaussian_kl
from result_output import emit


def _modes(scenario, hidden: np.ndarray, labels: np.ndarray) -> dict:
    out = {}
    for k, name in enumerate(scenario.mode_names):
        x = hidden[labels == k]
        cov = np.atleast_2d(np.cov(x.T)) if len(x) > 1 else np.zeros((hidden.shape[1],) * 2)
        out[name] = {"weight": float((labels == k).mean()), "mean": x.mean(0).tolist() if len(x) else None,
                     "std": np.sqrt(np.diag(cov)).tolist(), "principal_std": np.sqrt(np.linalg.eigvalsh(cov).clip(min=0)).tolist()}
    return out


@torch.no_grad()
def prior_shape(model, windows: torch.Tensor, n: int = 20000, seed: int = 0) -> dict:
    sc = model.scenario
    theta, true_modes = sc.sample_parameters(np.random.default_rng(seed), n)
    z = torch.randn(n, model.config.latent_dim, generator=torch.Generator().manual_seed(seed))
    learned = model.decode(z).double().numpy()
    mu, std = model.encode(windows)
    kl = gaussian_kl(mu, std)
    labels = sc.mode_of(sc.with_hidden(torch.as_tensor(theta, dtype=torch.float64), torch.as_tensor(learned)).numpy())
    return {"learned": _modes(sc, learned, labels),
            "true": _modes(sc, np.asarray(sc.hidden(theta), dtype=np.float64), np.asarray(true_modes)),
            "kl_per_latent_dim": kl.mean(0).tolist(), "posterior_mean_spread": mu.std(0).tolist()}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--models", nargs="+", required=True)
    ap.add_argument("--windows", type=int, default=2000, help="held-out windows for the latent use")
    ap.add_argument("--out", default=None, help="write the result as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    _, held_out = WindowDataset.load(args.dataset).split()
    windows = torch.as_tensor(held_out.windows[: args.windows], dtype=torch.float32)
    result = {path: prior_shape(load_model(path), windows) for path in args.models}
    emit(result, args.out)


if __name__ == "__main__":
    main()
