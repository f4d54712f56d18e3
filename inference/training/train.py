"""Training of the structured VAE from an unlabeled dataset of observation windows.

Only the windows, the states just before them and the robot's own (known) parameters are
used: the hidden parameters stored in the dataset are never read by the loss. Adam on the
negative ELBO (``vae.py``), gradient values clipped (reference: 50), minibatches of windows.

Speed: the decoder solves a game per window. Each window's last solution is kept and warm-
starts its next solve (the decoded parameters move little between epochs), which halves the
solver iterations after the first epoch; ``--no-warm-start`` turns this off.

Run folder ``runs/<scenario>__vae__<seed>__<time>/`` (or ``--out``): ``config.json``,
``checkpoint.pt`` (every epoch, tensors and plain data only; ``--resume`` continues from it,
read by ``checkpoints.load_checkpoint``), ``history.json`` and
``loss.png``. The final model is also written as ``model.pt`` + ``model.json``, the format
``checkpoints.load_model`` reads.

    python -m bayes_inverse.inference.training.train --dataset data/intersection.npz --epochs 30
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import WindowDataset
from bayes_inverse.solver import SolverOptions, WarmStart

from bayes_inverse.cli import non_negative_float, non_negative_int, positive_float, positive_int

from ..checkpoints import load_checkpoint, load_model, save_model
from ..vae import DECODERS, LATENT_PRIORS, StructuredVAE, VAEConfig, default_config

#: the fields of ``VAEConfig`` a training run may set (``TrainConfig.vae``, the command's flags)
VAE_FIELDS = ("latent_dim", "prediction_horizon", "likelihood_variance", "posterior_components", "preactivation_bound",
              "decoder", "latent_prior", "prior_components", "feature_variances")


@dataclass(frozen=True)
class TrainConfig:
    """Training run settings.

    Attributes:
        dataset: path of the ``.npz`` window dataset (``envs.datasets``).
        epochs: passes over the training split.
        batch_size: windows per step.
        lr: Adam learning rate (decays by cosine to ``lr_final`` over the run).
        lr_final: final learning rate.
        grad_clip: gradient value clipping.
        seed: seeds the initialization, the shuffling and the reparameterization noise.
        val_windows: validation windows evaluated per epoch (a fixed random subset).
        warm_start: warm-start each window's game solve from its previous solution.
        solver_tol: tolerance of the decoder's game solves.
        vae: the model's configuration where it differs from the scenario's default
            (``vae_config.default_config``): ``{field: value}`` of ``VAE_FIELDS`` (a dict or
            ``((field, value), ...)``; stored as sorted pairs). An ``"identity"`` decoder's latent
            has the hidden parameters' size unless ``latent_dim`` is given. A mixture prior's
            components come from the ``init`` model (e.g. ``empirical_bayes``'s fit); gradient
            training leaves them fixed.
        init: a model file (``checkpoints.load_model``) whose weights and feature statistics
            start the run instead of a random initialization (fine-tuning, or the encoder of a
            fitted prior); its scenario and network sizes must be this run's ("": none).
        init_encoder: a model file whose encoder starts this run's encoder, the rest from ``init``
            (required with it): e.g. a trained encoder of the same latent space for a newly fitted
            prior. Its encoder sizes, latent size, posterior components and feature statistics
            must be this run's; ``init``'s encoder may then differ (another posterior head). ("": none).
        freeze_decoder: train the encoder only, the decoder (so the generative model) held fixed.
    """

    dataset: str
    epochs: int = 30
    batch_size: int = 128
    lr: float = 1e-3
    lr_final: float = 1e-4
    grad_clip: float = 50.0
    seed: int = 0
    val_windows: int = 2048
    warm_start: bool = True
    solver_tol: float = 1e-6
    vae: tuple = ()
    init: str = ""
    init_encoder: str = ""
    freeze_decoder: bool = False

    def __post_init__(self):
        try:
            pairs = dict(self.vae)
        except (TypeError, ValueError):
            raise ValueError(f"TrainConfig.vae must be a dict or (field, value) pairs, got {self.vae!r}") from None
        unknown = sorted(set(pairs) - set(VAE_FIELDS))
        if unknown:
            raise ValueError(f"TrainConfig.vae: unknown field(s) {unknown}; a run may set {list(VAE_FIELDS)}")
        pairs = {k: tuple(v) if isinstance(v, list) else v for k, v in pairs.items()}
        object.__setattr__(self, "vae", tuple(sorted(pairs.items())))
        if self.init_encoder and not self.init:
            raise ValueError("init_encoder needs init (the model whose decoder and prior the run starts from)")

    def model_config(self, scenario, base: VAEConfig | None = None) -> VAEConfig:
        """The run's ``VAEConfig``: ``base`` (default: the scenario's) with ``vae`` applied."""
        over = dict(self.vae)
        if over.get("decoder") == "identity" and "latent_dim" not in over:
            over["latent_dim"] = scenario.hidden_dim
        return dataclasses.replace(base or default_config(scenario), **over)


def feature_statistics(windows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    f = windows.reshape(-1, windows.shape[-1])
    return torch.as_tensor(f.mean(0), dtype=torch.float32), torch.as_tensor(f.std(0).clip(min=1e-6), dtype=torch.float32)


class WarmStartCache:
    """Last solution of every training window, to warm-start its next solve."""

    def __init__(self, n: int, structure):
        """``n`` windows of games with ``structure`` (a ``TrajectoryGame.structure``)."""
        M, T, nc = structure.M, structure.T, structure.nc_stage
        self.U = torch.zeros(n, M, dtype=torch.float64)
        self.s = torch.zeros(n, T, nc, dtype=torch.float64)
        self.lam = torch.zeros(n, T, nc, dtype=torch.float64)
        self.valid = torch.zeros(n, dtype=torch.bool)

    def get(self, idx: torch.Tensor) -> WarmStart | None:
        v = self.valid[idx]
        if not v.any():
            return None
        return WarmStart(self.U[idx], self.s[idx], self.lam[idx], v)

    def put(self, idx: torch.Tensor, sol) -> None:
        ok = sol.converged.cpu()
        i = idx[ok]
        self.U[i] = sol.unknowns.detach().cpu()[ok]
        self.s[i] = sol.slacks.detach().cpu()[ok]
        self.lam[i] = sol.multipliers.detach().cpu()[ok]
        self.valid[idx] = ok


def evaluate_loss(model: StructuredVAE, data: dict, eps: torch.Tensor, opts: SolverOptions, batch_size: int = 512) -> dict:
    """Mean negative ELBO and its terms over ``data`` with fixed noise ``eps``."""
    tot, rec, kl, ok_n, n = 0.0, 0.0, 0.0, 0, len(data["windows"])
    with torch.no_grad():
        for lo in range(0, n, batch_size):
            sl = slice(lo, lo + batch_size)
            t = model.elbo(data["windows"][sl], data["before"][sl], data["theta"][sl], eps=eps[sl], solver_options=opts)
            ok = t.converged
            tot += float((t.reconstruction[ok] + model.config.kl_weight * t.kl[ok].double()).sum())
            rec += float(t.reconstruction[ok].sum())
            kl += float(t.kl[ok].sum())
            ok_n += int(ok.sum())
    m = max(ok_n, 1)
    return {"loss": tot / m, "reconstruction": rec / m, "kl": kl / m, "unconverged": n - ok_n}


ENCODER_FIELDS = ("latent_dim", "encoder_hidden", "posterior_components", "encoder_context")


def _initialize_from(model: StructuredVAE, path: str, encoder_path: str = "") -> None:
    """Copy the weights and feature statistics of the model file ``path`` into ``model``
    (``TrainConfig.init``), and with ``encoder_path`` the encoder of that file instead
    (``TrainConfig.init_encoder``); refuses a model of another scenario or other network sizes."""
    src = load_model(path, model.scenario)
    mine, theirs = model.config, src.config
    for f in ("latent_dim", "encoder_hidden", "decoder_hidden", "posterior_components", "encoder_context", "decoder",
              "latent_prior", "prior_components"):
        if getattr(mine, f) != getattr(theirs, f) and not (encoder_path and f in ("posterior_components", "encoder_context")):
            raise ValueError(f"init model {path} has {f}={getattr(theirs, f)!r}, this run {getattr(mine, f)!r}")
    state = src.state_dict()
    if encoder_path:
        enc = load_model(encoder_path, model.scenario)
        for f in ENCODER_FIELDS:
            if getattr(mine, f) != getattr(enc.config, f):
                raise ValueError(f"init_encoder model {encoder_path} has {f}={getattr(enc.config, f)!r}, this run {getattr(mine, f)!r}")
        for name in ("feature_mean", "feature_std"):
            if not torch.allclose(getattr(enc, name), getattr(src, name)):
                raise ValueError(f"init_encoder model {encoder_path} was trained with other feature statistics ({name}) "
                                 f"than the init model {path}")
        enc_part = ("encoder.", "context_")  # the encoder's weights and its context's normalization
        state = {n: t for n, t in state.items() if not n.startswith(enc_part)}
        state |= {n: t for n, t in enc.state_dict().items() if n.startswith(enc_part)}
    model.load_state_dict(state)


def dataset_tensors(d: WindowDataset) -> dict:
    return {"windows": torch.as_tensor(d.windows, dtype=torch.float32), "before": torch.as_tensor(d.before, dtype=torch.float64),
            "theta": torch.as_tensor(d.theta, dtype=torch.float64)}


def train(cfg: TrainConfig, out_dir: str | Path, resume: str | Path | None = None, progress: bool = True,
          vae_config: VAEConfig | None = None, scenario=None) -> dict:
    """Train a VAE; returns the history. See the module docstring for the run folder.

    ``scenario``: the scenario the dataset was made for, where it is not its name's default
    configuration (``make_scenario(name)``); the dataset's configuration must be its."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    raw = WindowDataset.load(cfg.dataset)
    scenario = make_scenario(raw.config["scenario"]) if scenario is None else scenario
    scenario.check_config(raw.config, what=f"dataset {cfg.dataset}")
    train_set, val_set = raw.split()
    if len(train_set) == 0:
        raise ValueError(f"dataset {cfg.dataset} has an empty training split")
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    mean, std = feature_statistics(train_set.windows)
    vcfg = cfg.model_config(scenario, vae_config)
    model = StructuredVAE(scenario, vcfg, mean, std)
    if vcfg.encoder_context:  # the context's normalization (an init model's replaces it below)
        model.set_context_statistics(torch.as_tensor(train_set.before), scenario.known_parameters(torch.as_tensor(train_set.theta)))
    if cfg.init:
        _initialize_from(model, cfg.init, cfg.init_encoder)
    if cfg.freeze_decoder:
        model.decoder.requires_grad_(False)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    tr = dataset_tensors(train_set)
    tr["theta"] = scenario.known_parameters(tr["theta"])  # the loss never sees the hidden entries
    va = dataset_tensors(val_set if len(val_set) else train_set)
    va["theta"] = scenario.known_parameters(va["theta"])
    vidx = torch.randperm(len(va["windows"]), generator=torch.Generator().manual_seed(cfg.seed + 1))[: cfg.val_windows]
    va = {k: v[vidx] for k, v in va.items()}
    val_eps = torch.randn(len(vidx), vcfg.latent_dim, generator=torch.Generator().manual_seed(cfg.seed + 2))
    from ..observation_model import prediction_game

    st = prediction_game(scenario, vcfg.prediction_horizon).structure
    K = model.games_per_window()  # games per window: one per posterior component
    cache = WarmStartCache(K * len(tr["windows"]), st) if cfg.warm_start else None
    opts = SolverOptions(tol=cfg.solver_tol)
    history: list[dict] = []
    start_epoch = 0
    (out / "config.json").write_text(json.dumps({"train": dataclasses.asdict(cfg), "vae": vcfg.to_dict(),
                                                 "scenario": scenario.config()}, indent=2))
    if resume is not None:
        ck = load_checkpoint(resume)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        gen.set_state(ck["generator"])
        history, start_epoch = ck["history"], ck["epoch"]
    n = len(tr["windows"])
    steps_per_epoch = math.ceil(n / cfg.batch_size)
    total = cfg.epochs * steps_per_epoch
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.perf_counter()
        perm = torch.randperm(n, generator=gen)
        sums = {"loss": 0.0, "reconstruction": 0.0, "kl": 0.0, "unconverged": 0, "iterations": 0.0}
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=steps_per_epoch, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch")
        for k in range(steps_per_epoch):
            step = epoch * steps_per_epoch + k
            for g in opt.param_groups:
                g["lr"] = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * step / max(total, 1)))
            idx = perm[k * cfg.batch_size : (k + 1) * cfg.batch_size]
            games = (idx[:, None] * K + torch.arange(K)).reshape(-1)  # the cache rows of the batch's games
            warm = cache.get(games) if cache is not None else None
            terms = model.elbo(tr["windows"][idx], tr["before"][idx], tr["theta"][idx], generator=gen, warm_start=warm,
                               solver_options=opts)
            opt.zero_grad()
            terms.loss.backward()
            torch.nn.utils.clip_grad_value_(model.parameters(), cfg.grad_clip)
            opt.step()
            if cache is not None:
                cache.put(games, terms.solution)
            ok = terms.converged
            sums["loss"] += float(terms.loss.detach())
            sums["reconstruction"] += float(terms.reconstruction[ok].mean()) if ok.any() else 0.0
            sums["kl"] += float(terms.kl[ok].mean()) if ok.any() else 0.0
            sums["unconverged"] += int((~ok).sum())
            sums["iterations"] += float(terms.solution.iterations.double().mean())
            if bar is not None:
                bar.set_postfix(loss=f"{float(terms.loss.detach()):.3f}", rec=f"{float(terms.reconstruction[ok].mean()):.3f}",
                                kl=f"{float(terms.kl[ok].mean()):.3f}", it=f"{float(terms.solution.iterations.double().mean()):.1f}")
                bar.update(1)
        if bar is not None:
            bar.close()
        val = evaluate_loss(model, va, val_eps, opts)
        rec = {"epoch": epoch + 1, "seconds": time.perf_counter() - t0, "lr": opt.param_groups[0]["lr"],
               **{f"train_{k}": (v / steps_per_epoch if k not in ("unconverged",) else v) for k, v in sums.items()},
               **{f"val_{k}": v for k, v in val.items()}}
        history.append(rec)
        # the warm-start cache is not saved: a resumed run's first epoch starts its solves cold
        ck = {"model": model.state_dict(), "optimizer": opt.state_dict(), "generator": gen.get_state(), "history": history,
              "epoch": epoch + 1}
        torch.save(ck, out / "checkpoint.pt")
        (out / "history.json").write_text(json.dumps(history, indent=2))
        _plot(history, out / "loss.png")
    save_model(model, out / "model.pt", extra={"history": history, "train": dataclasses.asdict(cfg)})
    return {"history": history, "model_path": str(out / "model.pt")}


def _plot(history: list[dict], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:  # pragma: no cover - matplotlib is in the dev/render extras
        return
    fig = Figure(figsize=(8, 3))
    FigureCanvasAgg(fig)
    ep = [h["epoch"] for h in history]
    for i, key in enumerate(("loss", "reconstruction", "kl")):
        ax = fig.add_subplot(1, 3, i + 1)
        ax.plot(ep, [h[f"train_{key}"] for h in history], label="train")
        ax.plot(ep, [h[f"val_{key}"] for h in history], label="validation")
        ax.set_title(key)
        ax.set_xlabel("epoch")
        if i == 0:
            ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Train the structured VAE on a window dataset.")
    d = {f.name: f.default for f in dataclasses.fields(TrainConfig)}  # the defaults are declared once, there
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--epochs", type=positive_int, default=d["epochs"], help=">= 1")
    ap.add_argument("--batch-size", type=positive_int, default=d["batch_size"], help=">= 1")
    ap.add_argument("--lr", type=positive_float, default=d["lr"], help="> 0")
    ap.add_argument("--lr-final", type=non_negative_float, default=d["lr_final"], help=">= 0")
    ap.add_argument("--seed", type=non_negative_int, default=d["seed"])
    ap.add_argument("--val-windows", type=positive_int, default=d["val_windows"], help=">= 1")
    vae = ap.add_argument_group("the model (default: the scenario's VAEConfig, the paper's)")
    vae.add_argument("--latent-dim", type=positive_int, help="latent size (default: the scenario's, 16 or 1; an identity decoder's: the hidden parameters')")
    vae.add_argument("--prediction-horizon", type=non_negative_int, help="horizon of the decoder's game (0: the bare game; default: the scenario's)")
    vae.add_argument("--likelihood-variance", type=positive_float, help="observation model variance, normalized units (default 0.5)")
    vae.add_argument("--feature-variances", type=positive_float, nargs="+", default=None, metavar="VAR",
                     help="the observation model's variance per observed feature, normalized units (in place of "
                          "--likelihood-variance; e.g. the data's observation noise, noise_feature_variances)")
    vae.add_argument("--posterior-components", type=positive_int, help="Gaussian components of the posterior q(z | y) (default 1, the paper's)")
    vae.add_argument("--preactivation-bound", type=non_negative_float,
                     help="penalize the decoder's pre-tanh outputs beyond this bound (default 0: none, the paper's)")
    vae.add_argument("--decoder", choices=DECODERS,
                     help="the decoder (mlp, the default: the paper's; identity: the latent is the pre-activations, for a "
                          "mixture prior fitted by empirical_bayes)")
    vae.add_argument("--latent-prior", choices=LATENT_PRIORS,
                     help="the latent prior (normal, the default: N(0, I), the paper's; mixture: the --init model's "
                          "Gaussian mixture, held fixed)")
    vae.add_argument("--prior-components", type=positive_int, help="components of a mixture prior (default 2)")
    ap.add_argument("--init", default=d["init"], help="start from this model file's weights (fine-tuning; default: random init)")
    ap.add_argument("--init-encoder", default=d["init_encoder"],
                    help="with --init: start the encoder from this model file's (same encoder sizes, latent, posterior "
                         "components and feature statistics), e.g. a trained encoder for a newly fitted prior")
    ap.add_argument("--freeze-decoder", action="store_true", default=d["freeze_decoder"],
                    help="train the encoder only, the decoder held fixed")
    ap.add_argument("--no-warm-start", action="store_true", default=not d["warm_start"])
    ap.add_argument("--out", default=None, help="run folder (default runs/<scenario>__vae__<seed>__<time>)")
    ap.add_argument("--resume", default=None, help="checkpoint.pt of an interrupted run (same --out)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    cfg = TrainConfig(args.dataset, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, lr_final=args.lr_final,
                      seed=args.seed, val_windows=args.val_windows, warm_start=not args.no_warm_start,
                      vae={k: getattr(args, k) for k in VAE_FIELDS if getattr(args, k) is not None}, init=args.init,
                      init_encoder=args.init_encoder, freeze_decoder=args.freeze_decoder)
    if args.out is None:
        name = WindowDataset.load(args.dataset).config["scenario"]
        out = Path("runs") / f"{name}__vae__{args.seed}__{time.strftime('%Y%m%d-%H%M%S')}"
    else:
        out = Path(args.out).expanduser()
        if out.exists() and not out.is_dir():
            ap.error(f"argument --out: {args.out} exists and is not a folder")
    out = out.resolve()  # the run folder as written, whatever the working directory
    result = train(cfg, out, resume=args.resume, progress=not args.quiet)
    last = result["history"][-1]
    print(json.dumps({"run": str(out), "model": result["model_path"], "epochs": last["epoch"], "val_loss": last["val_loss"]}))


if __name__ == "__main__":
    main()
