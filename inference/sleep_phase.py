"""The encoder trained on the model's own simulations (the sleep phase of wake-sleep).

The ELBO trains ``q(z | y)`` by the reverse KL to the posterior, which is mode-seeking: a
one-component ``q`` picks one mode of a two-mode posterior and is overconfident there. When
the generative model is fixed (an empirical-Bayes prior, ``inference/empirical_prior.py``, or
any trained model whose decoder and prior are kept), the encoder can instead be fitted by the
*forward* KL, averaged over the model's joint distribution of latents and windows:

    z ~ p(z),  before, theta_known ~ the training windows,  y = predict(d(z), before) + noise
    loss = E[-log q(z | y)]

whose minimizer over all ``q`` is the model's exact posterior ``p(z | y, before)`` (the encoder
sees the window only; its first step carries ``before``). The forward KL is mass-covering: a
``K``-component ``q`` keeps every mode a window leaves open, which is what calibration needs.
The noise is the model's own observation model: Gaussian in z-scored feature units with
variance ``likelihood_variance``.

The simulations cost one batched game solve each (``simulate``), made once; the training is
then the encoder's MLP only, with fresh observation noise every epoch, so it runs in minutes
for as many epochs as wanted. Simulations whose solve did not converge are dropped (counted in
the record). Nothing of the decoder or the prior changes.

    python -m bayes_inverse.inference.sleep_phase --model runs/eb/prior.pt --dataset data/highway.npz \\
        --out runs/eb/sleep [--simulations 50000] [--epochs 40] [--posterior-components 2]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import torch
from bayes_inverse.envs.datasets import WindowDataset

from .checkpoints import load_model, save_model
from .latent_prior import mixture_log_density
from .vae import StructuredVAE

Tensor = torch.Tensor


@dataclasses.dataclass(frozen=True)
class SleepPhaseConfig:
    """Sizes of the simulation and of the encoder's training (module docstring)."""

    simulations: int = 50_000  #: simulated windows (one game solve each)
    epochs: int = 40
    batch_size: int = 512
    lr: float = 1e-3
    lr_final: float = 1e-5  #: cosine decay to this
    val_share: float = 0.1  #: share of the simulations held out for the validation loss
    solve_batch: int = 4096  #: games per solver call

    def __post_init__(self):
        if min(self.simulations, self.epochs, self.batch_size, self.solve_batch) < 1:
            raise ValueError(f"simulations, epochs, batch_size and solve_batch must be >= 1, got {self}")
        if not (self.lr > 0 and 0 <= self.lr_final <= self.lr and 0 < self.val_share < 1):
            raise ValueError(f"need lr > 0, 0 <= lr_final <= lr and val_share in (0, 1), got {self}")


@torch.no_grad()
def simulate(model: StructuredVAE, data: WindowDataset, n: int, generator: torch.Generator,
             solve_batch: int = 4096) -> dict:
    """``n`` draws of the model's joint: latents ``z (n, latent)`` from its prior, each paired
    with the start state and known parameters of a training window drawn uniformly (with
    replacement), and the noise-free predicted window ``mean (n, W, F)`` (z-scored features);
    ``converged (n,)`` says which solves converged (the others' ``mean`` is not to be used)."""
    sc = model.scenario
    rows = torch.randint(len(data), (n,), generator=generator)
    z = model.draw_prior_latents(generator, n, 1)[:, 0].to(model.feature_mean.dtype)
    theta_h = model.decode(z)
    before = torch.as_tensor(data.before, dtype=torch.float64)[rows]
    known = sc.known_parameters(torch.as_tensor(data.theta, dtype=torch.float64))[rows]
    mean = torch.empty(n, sc.window, sc.feature_dim, dtype=torch.float32)
    converged = torch.zeros(n, dtype=torch.bool)
    for lo in range(0, n, solve_batch):
        sl = slice(lo, lo + solve_batch)
        pred, sol = model.predict(theta_h[sl], before[sl], known[sl])
        m = model.normalize(pred.to(model.feature_mean.dtype))
        mean[sl] = m
        converged[sl] = sol.converged & torch.isfinite(m).flatten(1).all(-1)
    return {"z": z, "mean": mean, "converged": converged, "rows": rows}


def posterior_nll(model: StructuredVAE, windows: Tensor, z: Tensor) -> Tensor:
    """``-log q(z | y)`` of latents ``z (B, latent)`` under the encoder's posterior of windows
    ``(B, W, F)`` (raw feature units), ``(B,)``."""
    log_w, mu, std = model.encode_mixture(windows)
    return -mixture_log_density(z[:, None].to(mu), log_w, mu, std)[:, 0]


def _noisy_windows(model: StructuredVAE, mean: Tensor, generator: torch.Generator) -> Tensor:
    """Windows in raw feature units: the z-scored ``mean`` plus the observation model's noise."""
    noise = math.sqrt(model.config.likelihood_variance) * torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
    return (mean + noise) * model.feature_std + model.feature_mean


def train_encoder(model: StructuredVAE, data: WindowDataset, config: SleepPhaseConfig | None = None,
                  generator: torch.Generator | None = None, progress: bool = False) -> dict:
    """Fit ``model``'s encoder to its own simulations (module docstring), in place; returns the
    record: the simulations' convergence, their time, and per epoch the training and
    validation loss (mean ``-log q(z | y)``; the validation windows keep one noise draw)."""
    cfg = config or SleepPhaseConfig()
    g = generator or torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    sims = simulate(model, data, cfg.simulations, g, cfg.solve_batch)
    t_sim = time.perf_counter() - t0
    ok = sims["converged"]
    z, mean = sims["z"][ok], sims["mean"][ok]
    n_val = max(1, round(cfg.val_share * len(z)))
    if len(z) - n_val < 1:
        raise ValueError(f"{int(ok.sum())} of {cfg.simulations} simulations converged: too few to train on")
    z_val, y_val = z[:n_val], _noisy_windows(model, mean[:n_val], g)
    z_tr, m_tr = z[n_val:], mean[n_val:]
    params = list(model.encoder.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr)
    steps = cfg.epochs * math.ceil(len(z_tr) / cfg.batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=cfg.lr_final)
    history = []
    for epoch in range(cfg.epochs):
        order = torch.randperm(len(z_tr), generator=g)
        total = 0.0
        for lo in range(0, len(order), cfg.batch_size):
            idx = order[lo : lo + cfg.batch_size]
            loss = posterior_nll(model, _noisy_windows(model, m_tr[idx], g), z_tr[idx]).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
        with torch.no_grad():
            val = float(posterior_nll(model, y_val, z_val).mean())
        history.append({"epoch": epoch + 1, "train_nll": total / len(z_tr), "val_nll": val})
        if progress:
            print(json.dumps(history[-1]), flush=True)
    return {"config": dataclasses.asdict(cfg), "simulations": cfg.simulations, "converged": int(ok.sum()),
            "seconds_simulation": t_sim, "seconds": time.perf_counter() - t0, "history": history}


def with_posterior_components(model: StructuredVAE, k: int) -> StructuredVAE:
    """A copy of ``model`` whose encoder has a fresh ``k``-component posterior head (everything
    else, decoder, prior and feature statistics, the same); ``model`` itself if it has ``k``."""
    if k == model.config.posterior_components:
        return model
    cfg = dataclasses.replace(model.config, posterior_components=k)
    new = StructuredVAE(model.scenario, cfg, model.feature_mean, model.feature_std)
    state = {name: t for name, t in model.state_dict().items() if not name.startswith("encoder.")}
    missing, unexpected = new.load_state_dict(state, strict=False)
    if unexpected or any(not name.startswith("encoder.") for name in missing):
        raise RuntimeError(f"state mismatch: missing {missing}, unexpected {unexpected}")
    return new


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    d = {f.name: f.default for f in dataclasses.fields(SleepPhaseConfig)}
    ap.add_argument("--model", required=True, help="model file whose decoder and prior are kept (e.g. an empirical prior)")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", required=True, help="run folder (model.pt, record.json)")
    for name in ("simulations", "epochs", "batch_size", "solve_batch"):
        ap.add_argument(f"--{name.replace('_', '-')}", type=int, default=d[name])
    for name in ("lr", "lr_final", "val_share"):
        ap.add_argument(f"--{name.replace('_', '-')}", type=float, default=d[name])
    ap.add_argument("--posterior-components", type=int, default=0, help="components of q (0: the model's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    raw = WindowDataset.load(args.dataset)
    model = load_model(args.model)
    model.scenario.check_config(raw.config, what=f"dataset {args.dataset}")
    train_set, _ = raw.split()
    torch.manual_seed(args.seed)
    if args.posterior_components:
        model = with_posterior_components(model, args.posterior_components)
    cfg = SleepPhaseConfig(**{k: getattr(args, k) for k in d})
    record = train_encoder(model, train_set, cfg, torch.Generator().manual_seed(args.seed), progress=not args.quiet)
    record.update({"init": args.model, "dataset": args.dataset, "seed": args.seed})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_model(model, out / "model.pt", extra={"sleep_phase": {k: v for k, v in record.items() if k != "history"}})
    (out / "record.json").write_text(json.dumps(record, indent=1))
    print(json.dumps({"model": str(out / "model.pt"), "seconds": record["seconds"],
                      "val_nll": record["history"][-1]["val_nll"]}))


if __name__ == "__main__":
    main()
