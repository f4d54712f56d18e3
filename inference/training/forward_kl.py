"""The encoder fitted by the forward KL to a fixed generative model: wake and sleep phases.

The ELBO trains ``q(z | y)`` by the reverse KL to the posterior, which is mode-seeking: a
one-component ``q`` picks one mode of a two-mode posterior and is overconfident there. When
the generative model is fixed (an empirical-Bayes prior, ``inference/empirical_prior.py``, or
any trained model whose decoder and prior are kept), the encoder can instead be fitted by the
*forward* KL, ``E_y KL(p(z | y) || q(z | y))``, which is mass-covering: a ``K``-component
``q`` keeps every mode a window leaves open, which is what calibration needs. Two estimates of
it, as in reweighted wake-sleep (Bornschein and Bengio, 2015):

- ``sleep``: the average over the model's own joint. ``z ~ p(z)``, the start state and known
  parameters of a training window drawn uniformly, ``y`` the predicted window plus the
  observation model's noise (Gaussian in z-scored feature units, variance
  ``likelihood_variance``); loss ``-log q(z | y)``. Its minimizer over all ``q`` is the
  model's posterior given the window alone, averaged over the start states that could have
  produced it. That is the exact posterior ``p(z | y, x_0, theta_known)`` only where the
  window shows the start state; where the features leave part of it out (the highway's
  positions, hence whether the human is blocked) the encoder needs the start state and the
  known parameters as inputs (``--encoder-context``, ``VAEConfig.encoder_context``). The
  windows it trains on are the model's, not the data's.
- ``wake``: the average over the training windows themselves. Per window, ``candidates``
  draws ``z_j`` of the prior, weighted by the observation likelihood (self-normalized
  importance sampling of the exact posterior); loss ``-sum_j w_j log q(z_j | y)``.

Both cost one batched game solve per simulation or candidate, made once before training
(``simulate``, ``wake_targets``); the training is then the encoder's MLP only (fresh noise
every epoch for the sleep phase), so it runs in minutes for as many epochs as wanted.
The sleep phase's simulations can be made in shards, one process each under its own seed, and
pooled (``--save-simulations F --simulate-only``, then ``--from-simulations F1 F2 ...``;
``inference/sleep_simulations.py``). ``--sleep-episodes N`` draws the sleep phase's joint as the
data were made instead: ``N`` closed-loop episodes of the scenario from prior draws, every window
with the start state its own episode reached (``sleep_simulations.simulate_episodes``; the
start state then carries what the play says about the hidden parameters, as in the data).
``objective = "both"`` adds the two losses. Solves that did not converge are dropped
(simulations) or weighted 0 (candidates), and counted in the record. Nothing of the decoder
or the prior changes.

    python -m bayes_inverse.inference.training.forward_kl --model runs/eb/prior.pt --dataset data/highway.npz \\
        --out runs/eb/wake --objective wake [--posterior-components 3] [--encoder-context]
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset

from ..checkpoints import load_model, save_model
from ..latent_prior import mixture_log_density
from ..refinement import log_likelihood
from ..vae import StructuredVAE
from .sleep_simulations import ENCODER_PREFIXES, load_simulations, save_simulations, simulate_episodes

Tensor = torch.Tensor

OBJECTIVES = ("sleep", "wake", "both")


@dataclasses.dataclass(frozen=True)
class ForwardKLConfig:
    """Sizes of the targets and of the encoder's training (module docstring)."""

    objective: str = "wake"  #: one of OBJECTIVES
    simulations: int = 50_000  #: sleep: simulated windows (one game solve each)
    wake_windows: int = 4000  #: wake: training windows
    candidates: int = 100  #: wake: prior draws per window (one game solve each)
    epochs: int = 40
    batch_size: int = 512
    lr: float = 1e-3
    lr_final: float = 1e-5  #: cosine decay to this
    val_share: float = 0.1  #: share of the simulations / windows held out for the validation loss
    solve_batch: int = 4096  #: games per solver call
    #: keep the encoder of the epoch with the lowest validation loss (the sum of the objectives'), not the last one's
    keep_best: bool = False

    def __post_init__(self):
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if min(self.simulations, self.wake_windows, self.candidates, self.epochs, self.batch_size, self.solve_batch) < 1:
            raise ValueError(f"simulations, wake_windows, candidates, epochs, batch_size and solve_batch must be >= 1, "
                             f"got {self}")
        if not (self.lr > 0 and 0 <= self.lr_final <= self.lr and 0 < self.val_share < 1):
            raise ValueError(f"need lr > 0, 0 <= lr_final <= lr and val_share in (0, 1), got {self}")


def _known(model: StructuredVAE, data: WindowDataset, rows: Tensor) -> tuple[Tensor, Tensor]:
    before = torch.as_tensor(data.before, dtype=torch.float64)[rows]
    known = model.scenario.known_parameters(torch.as_tensor(data.theta, dtype=torch.float64))[rows]
    return before, known


@torch.no_grad()
def simulate(model: StructuredVAE, data: WindowDataset, n: int, generator: torch.Generator,
             solve_batch: int = 4096) -> dict:
    """``n`` draws of the model's joint: latents ``z (n, latent)`` from its prior, each paired
    with the start state and known parameters of a training window ``rows (n,)`` drawn uniformly
    (with replacement), and the noise-free predicted window ``mean (n, W, F)`` (z-scored
    features); ``converged (n,)`` says which solves converged (the others' ``mean`` is not to be used)."""
    sc = model.scenario
    rows = torch.randint(len(data), (n,), generator=generator)
    z = model.draw_prior_latents(generator, n, 1)[:, 0].to(model.feature_mean.dtype)
    theta_h = model.decode(z)
    before, known = _known(model, data, rows)
    mean = torch.empty(n, sc.window, sc.feature_dim, dtype=torch.float32)
    converged = torch.zeros(n, dtype=torch.bool)
    for lo in range(0, n, solve_batch):
        sl = slice(lo, lo + solve_batch)
        pred, sol = model.predict(theta_h[sl], before[sl], known[sl])
        m = model.normalize(pred.to(model.feature_mean.dtype))
        mean[sl] = m
        converged[sl] = sol.converged & torch.isfinite(m).flatten(1).all(-1)
    return {"z": z, "mean": mean, "converged": converged, "rows": rows}


@torch.no_grad()
def wake_targets(model: StructuredVAE, data: WindowDataset, n: int, candidates: int, generator: torch.Generator,
                 solve_batch: int = 4096) -> dict:
    """Importance-sampled posteriors of ``n`` training windows ``rows (n,)`` (drawn without
    replacement): ``candidates`` prior latents ``z (n, S, latent)`` each and their normalized
    weights ``w (n, S)`` (the observation likelihood; 0 where the solve failed); ``ok (n,)``:
    windows with a converged candidate; ``ess (n,)``: the weights' effective sample size (NaN
    where no candidate converged)."""
    rows = torch.randperm(len(data), generator=generator)[: min(n, len(data))]
    z = model.draw_prior_latents(generator, len(rows), candidates).to(model.feature_mean.dtype)
    before, known = _known(model, data, rows)
    ll = log_likelihood(model, model.decode(z).double(), torch.as_tensor(data.windows)[rows], before, known, solve_batch)
    ok = torch.isfinite(ll).any(-1)
    w = torch.softmax(torch.where(ok[:, None], ll, torch.zeros_like(ll)), -1).float()
    w = torch.where(ok[:, None], w, torch.zeros_like(w))
    ess = torch.where(ok, 1.0 / (w**2).sum(-1).clamp(min=1e-30), torch.full_like(w[:, 0], math.nan))
    return {"rows": rows, "z": z, "w": w, "ok": ok, "ess": ess, "converged": torch.isfinite(ll)}


def posterior_log_density(model: StructuredVAE, windows: Tensor, z: Tensor, before: Tensor | None = None,
                          theta_known: Tensor | None = None) -> Tensor:
    """``log q(z | y)`` of latents ``z (B, S, latent)`` under the encoder's posterior of windows
    ``(B, W, F)`` (raw feature units; ``before``, ``theta_known`` as for ``encode_mixture``): ``(B, S)``."""
    log_w, mu, std = model.encode_mixture(windows, before, theta_known)
    return mixture_log_density(z.to(mu), log_w, mu, std)


def sleep_validation_rows(converged: int, share: float) -> int:
    """How many of ``converged`` simulations the sleep phase holds out (its first ones) for the validation loss."""
    return max(1, round(share * converged))


def _held_out_episodes(episode: Tensor, share: float, generator: torch.Generator) -> Tensor:
    """Mask of the rows whose episode is held out: whole episodes in random order until about
    ``share`` of the rows (windows of one episode overlap, so a split by row would not hold out)."""
    eps, counts = torch.unique(episode, return_counts=True)
    order = torch.randperm(len(eps), generator=generator)
    cum = counts[order].cumsum(0)
    n = int((cum < share * len(episode)).sum()) + 1
    return torch.isin(episode, eps[order[:n]])


def _noisy_windows(model: StructuredVAE, mean: Tensor, generator: torch.Generator) -> Tensor:
    """Windows in raw feature units: the z-scored ``mean`` plus the observation model's noise."""
    noise = model.observation_noise(mean.shape, generator, mean.dtype)
    return (mean + noise) * model.feature_std + model.feature_mean


def _sleep_loss(model, z, windows, before, known):
    return -posterior_log_density(model, windows, z[:, None], before, known)[:, 0].mean()


def _wake_loss(model, z, w, windows, before, known):
    return -(w * posterior_log_density(model, windows, z, before, known)).sum(-1).mean()


def train_encoder(model: StructuredVAE, data: WindowDataset, config: ForwardKLConfig | None = None,
                  generator: torch.Generator | None = None, on_epoch: Callable[[dict], None] | None = None,
                  simulations: dict | None = None) -> dict:
    """Fit ``model``'s encoder by the forward KL (module docstring), in place; returns the
    record: the targets' solves and convergence, the wake weights' median effective sample
    size, and per epoch the training and validation losses (``sleep_val``: mean ``-log q(z |
    y)`` on held-out simulations with one noise draw; ``wake_val``: the wake loss on the windows
    of held-out episodes), and with ``config.keep_best`` the ``best_epoch`` whose encoder is kept
    (the lowest sum of the validation losses). ``on_epoch``: called with each epoch's row of that history.
    ``simulations``: the sleep phase's simulations as ``simulate`` returns them, made before
    (e.g. in shards, ``sleep_simulations.load_simulations``) instead of ``config.simulations``
    new ones."""
    cfg = config or ForwardKLConfig()
    g = generator or torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    record: dict = {"config": dataclasses.asdict(cfg)}
    parts = {}
    if cfg.objective in ("sleep", "both"):
        sims = simulations if simulations is not None else simulate(model, data, cfg.simulations, g, cfg.solve_batch)
        ok = sims["converged"]
        z, mean = sims["z"][ok], sims["mean"][ok]
        before, known = _known(model, data, sims["rows"][ok])
        n_val = sleep_validation_rows(len(z), cfg.val_share)
        if len(z) - n_val < 1:
            raise ValueError(f"{int(ok.sum())} of {len(ok)} simulations converged: too few to train on")
        parts["sleep"] = {"train": (z[n_val:], mean[n_val:], before[n_val:], known[n_val:]),
                          "val": (z[:n_val], _noisy_windows(model, mean[:n_val], g), before[:n_val], known[:n_val])}
        record["sleep"] = {"simulations": len(ok), "converged": int(ok.sum()), "made_before": simulations is not None}
        record["config"]["simulations"] = len(ok)
    if cfg.objective in ("wake", "both"):
        tg = wake_targets(model, data, cfg.wake_windows, cfg.candidates, g, cfg.solve_batch)
        ok = tg["ok"]
        rows = tg["rows"][ok]
        y = torch.as_tensor(data.windows, dtype=torch.float32)[rows]
        z, w = tg["z"][ok], tg["w"][ok]
        before, known = _known(model, data, rows)
        val = _held_out_episodes(torch.as_tensor(data.episode)[rows], cfg.val_share, g)
        if val.all() or not val.any():
            raise ValueError(f"{int(ok.sum())} of {len(ok)} windows have a converged candidate, from "
                             f"{len(torch.unique(torch.as_tensor(data.episode)[rows]))} episodes: too few to train on")
        parts["wake"] = {"train": (z[~val], w[~val], y[~val], before[~val], known[~val]),
                         "val": (z[val], w[val], y[val], before[val], known[val])}
        record["wake"] = {"windows": len(ok), "candidates": cfg.candidates, "windows_used": int(ok.sum()),
                          "converged_percent": float(100 * tg["converged"].double().mean()),
                          "median_effective_sample_size": float(tg["ess"][ok].median())}
    record["seconds_targets"] = time.perf_counter() - t0
    opt = torch.optim.Adam(model.encoder.parameters(), lr=cfg.lr)
    sizes = {k: len(p["train"][0]) for k, p in parts.items()}
    n_batches = max(math.ceil(s / cfg.batch_size) for s in sizes.values())
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.epochs * n_batches, eta_min=cfg.lr_final)
    history = []
    best = (math.inf, 0, None)  # (validation loss, epoch, encoder state) for keep_best
    for epoch in range(cfg.epochs):
        # each objective's rows in n_batches batches (the smaller set's batches are smaller, or
        # empty where it has fewer rows than batches)
        orders = {k: torch.randperm(s, generator=g).tensor_split(n_batches) for k, s in sizes.items()}
        totals = dict.fromkeys(parts, 0.0)
        for b in range(n_batches):
            loss = 0.0
            if "sleep" in parts and len(orders["sleep"][b]):
                idx = orders["sleep"][b]
                zs, ms, bs, ks = parts["sleep"]["train"]
                sl = _sleep_loss(model, zs[idx], _noisy_windows(model, ms[idx], g), bs[idx], ks[idx])
                loss = loss + sl
                totals["sleep"] += float(sl.detach()) * len(idx)
            if "wake" in parts and len(orders["wake"][b]):
                idx = orders["wake"][b]
                zw, ww, yw, bw, kw = parts["wake"]["train"]
                wl = _wake_loss(model, zw[idx], ww[idx], yw[idx], bw[idx], kw[idx])
                loss = loss + wl
                totals["wake"] += float(wl.detach()) * len(idx)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
        row = {"epoch": epoch + 1}
        with torch.no_grad():
            for k, p in parts.items():
                row[f"{k}_train"] = totals[k] / sizes[k]
                row[f"{k}_val"] = float(_sleep_loss(model, *p["val"]) if k == "sleep" else _wake_loss(model, *p["val"]))
        history.append(row)
        if on_epoch is not None:
            on_epoch(row)
        val = sum(row[f"{k}_val"] for k in parts)
        if cfg.keep_best and val < best[0]:
            best = (val, epoch + 1, copy.deepcopy(model.encoder.state_dict()))
    if cfg.keep_best and best[2] is not None:
        model.encoder.load_state_dict(best[2])
        record["best_epoch"] = best[1]
    record.update({"seconds": time.perf_counter() - t0, "history": history})
    return record


def with_encoder(model: StructuredVAE, components: int | None = None, context: bool | None = None,
                 data: WindowDataset | None = None, fresh: bool = False) -> StructuredVAE:
    """A copy of ``model`` with a fresh encoder of ``components`` posterior components that sees
    the windows' start states and known parameters or not (``context``; ``None``: as ``model``'s);
    everything else (decoder, prior and feature statistics) the same, copied. ``model`` itself,
    its encoder as trained, if both are its own (unless ``fresh``: a new encoder of the same
    architecture). A new context encoder's normalization comes from
    ``data``'s rows, or is ``model``'s own where it has one and no ``data`` is given."""
    k = model.config.posterior_components if components is None else components
    c = model.config.encoder_context if context is None else context
    if not fresh and k == model.config.posterior_components and c == model.config.encoder_context:
        return model
    cfg = dataclasses.replace(model.config, posterior_components=k, encoder_context=c)
    new = StructuredVAE(model.scenario, cfg, model.feature_mean.clone(), model.feature_std.clone())
    state = {name: t for name, t in model.state_dict().items() if not name.startswith(ENCODER_PREFIXES)}
    missing, unexpected = new.load_state_dict(state, strict=False)
    if unexpected or any(not name.startswith(ENCODER_PREFIXES) for name in missing):
        raise RuntimeError(f"state mismatch: missing {missing}, unexpected {unexpected}")
    if c and data is not None:
        new.set_context_statistics(*_known(new, data, torch.arange(len(data))))
    elif c and model.config.encoder_context:
        new.context_mean.copy_(model.context_mean)
        new.context_std.copy_(model.context_std)
    elif c:
        raise ValueError("a new context encoder needs data: its context's normalization comes from its rows")
    return new


def with_posterior_components(model: StructuredVAE, k: int) -> StructuredVAE:
    """``with_encoder(model, k)``: a fresh ``k``-component encoder of the same input."""
    return with_encoder(model, k)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    d = {f.name: f.default for f in dataclasses.fields(ForwardKLConfig)}
    ap.add_argument("--model", required=True, help="model file whose decoder and prior are kept (e.g. an empirical prior)")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", help="run folder (model.pt, record.json); not with --simulate-only")
    ap.add_argument("--objective", choices=OBJECTIVES, default=None,
                    help=f"default: sleep with --save-simulations or --from-simulations, else {d['objective']}")
    for name in ("simulations", "wake_windows", "candidates", "epochs", "batch_size", "solve_batch"):
        ap.add_argument(f"--{name.replace('_', '-')}", type=int, default=d[name])
    for name in ("lr", "lr_final", "val_share"):
        ap.add_argument(f"--{name.replace('_', '-')}", type=float, default=d[name])
    ap.add_argument("--keep-best", action="store_true",
                    help="keep the encoder of the epoch with the lowest validation loss, not the last one's")
    ap.add_argument("--posterior-components", type=int, default=0, help="components of q (0: the model's)")
    ap.add_argument("--encoder-context", action="store_true",
                    help="a fresh encoder that also sees each window's start state and known parameters (VAEConfig.encoder_context)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--save-simulations", metavar="FILE", help="keep the sleep phase's simulations (.npz)")
    ap.add_argument("--simulate-only", action="store_true",
                    help="only make and keep the simulations (--save-simulations), e.g. one shard per process")
    ap.add_argument("--from-simulations", nargs="+", metavar="FILE",
                    help="train on kept simulations (pooled; each shard made under its own --seed) instead of new ones")
    ap.add_argument("--sleep-episodes", type=int, default=0, metavar="N",
                    help="the sleep phase on the windows of N simulated closed-loop episodes of prior draws "
                         "(sleep_simulations.simulate_episodes) instead of --simulations window simulations")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.sleep_episodes < 0:
        ap.error(f"--sleep-episodes must be >= 0, got {args.sleep_episodes}")
    if args.sleep_episodes and (args.from_simulations or args.save_simulations or args.simulate_only):
        ap.error("--sleep-episodes simulates episodes for this training: it takes none of --from-simulations, "
                 "--save-simulations, --simulate-only")
    if args.sleep_episodes and args.objective not in (None, "sleep"):
        ap.error(f"--sleep-episodes is the sleep phase's: --objective sleep, got {args.objective}")
    if args.posterior_components < 0:
        ap.error(f"--posterior-components must be >= 0 (0: the model's), got {args.posterior_components}")
    if args.simulate_only and not args.save_simulations:
        ap.error("--simulate-only needs --save-simulations")
    if args.from_simulations and (args.save_simulations or args.simulate_only):
        ap.error("--from-simulations trains on kept simulations; it takes neither --save-simulations nor --simulate-only")
    if (args.from_simulations or args.save_simulations) and args.objective == "wake":
        ap.error("simulations are the sleep phase's: --objective sleep or both")
    if args.objective is None:
        args.objective = "sleep" if (args.from_simulations or args.save_simulations or args.sleep_episodes) else d["objective"]
    if not args.simulate_only and not args.out:
        ap.error("--out is required (the run folder), except with --simulate-only")
    if args.threads:
        torch.set_num_threads(args.threads)
    raw = WindowDataset.load(args.dataset)
    model = load_model(args.model)
    model.scenario.check_config(raw.config, what=f"dataset {args.dataset}")
    train_set, _ = raw.split()
    torch.manual_seed(args.seed)
    # 0 components: the model's; without --encoder-context: the model's input (with_encoder returns model unchanged)
    model = with_encoder(model, args.posterior_components if args.posterior_components > 0 else None,
                         True if args.encoder_context else None, train_set)
    cfg = ForwardKLConfig(**{k: getattr(args, k) for k in d})
    g = torch.Generator().manual_seed(args.seed)
    sims = None
    if args.from_simulations:
        sims = load_simulations(args.from_simulations, model, train_set)
        if args.seed in sims["seeds"]:
            ap.error(f"--seed {args.seed} is a shard's (--from-simulations seeds {sims['seeds']}): the training's noise "
                     f"would repeat that shard's draws; give the training a seed of its own")
    elif args.save_simulations:
        t0 = time.perf_counter()
        sims = simulate(model, train_set, cfg.simulations, g, cfg.solve_batch)
        path = save_simulations(args.save_simulations, sims, model, train_set, seed=args.seed)
        if args.simulate_only:
            print(json.dumps({"simulations": str(path), "made": cfg.simulations, "converged": int(sims["converged"].sum()),
                              "seconds": time.perf_counter() - t0}))
            return
    windows, episodes = train_set, None
    if args.sleep_episodes:  # their own streams, apart from the training's noise (g)
        episode_seed, latent_seed = (int(v) for v in np.random.SeedSequence([args.seed, 1]).generate_state(2))
        windows, sims, episodes = simulate_episodes(model, args.sleep_episodes, episode_seed,
                                                    torch.Generator().manual_seed(latent_seed))
    record = train_encoder(model, windows, cfg, g, simulations=sims,
                           on_epoch=None if args.quiet else lambda row: print(json.dumps(row), flush=True))
    record.update({"init": args.model, "dataset": args.dataset, "seed": args.seed})
    if episodes is not None:
        record["sleep"]["episodes"] = episodes
    if args.from_simulations:
        record["sleep"]["from_simulations"] = list(args.from_simulations)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_model(model, out / "model.pt", extra={"forward_kl": {k: v for k, v in record.items() if k != "history"}})
    (out / "record.json").write_text(json.dumps(record, indent=1))
    print(json.dumps({"model": str(out / "model.pt"), "seconds": record["seconds"], "last_epoch": record["history"][-1]}))


if __name__ == "__main__":
    main()
