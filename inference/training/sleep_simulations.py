"""The sleep phase's simulations kept on disk, so that they can be made in shards.

``forward_kl.simulate`` costs one game solve per simulated window, and under the closed-loop
prediction a window is a whole receding-horizon replay (15 solves). On the 4-player scenario
20,000 of them are over an hour of one core, so they are made by several processes (one per
core, each its own seed) and pooled for one training run:

    forward_kl --model M --dataset D --simulations 10000 --seed 1 --save-simulations runs/s1.npz --simulate-only
    forward_kl --model M --dataset D --simulations 10000 --seed 2 --save-simulations runs/s2.npz --simulate-only
    forward_kl --model M --dataset D --from-simulations runs/s1.npz runs/s2.npz --seed 0 --out runs/sleep

(``--save-simulations`` and ``--from-simulations`` make the sleep phase the default objective.)

A file holds numbers and two strings only (loaded without pickle): the latents, the noise-free
predicted windows, which solves converged, the training rows whose start states they used, the
seed they were drawn under, and two fingerprints, one of the generative model (everything but
the encoder) and one of the training split. Pooling refuses files of another model or split,
since their windows would not be draws of this model's joint, and files of one seed (their
rows would repeat) or holding the same simulations twice. The training's own seed must differ
from every shard's, or its noise would repeat a shard's draws (``forward_kl`` refuses it).
"""
from __future__ import annotations

import hashlib
import json
import os
import time
import zipfile
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset, generate_episodes, slice_windows

from ..vae import StructuredVAE

Tensor = torch.Tensor

FIELDS = ("z", "mean", "converged", "rows")
ENCODER_PREFIXES = ("encoder.", "context_")  #: state entries that are the encoder's, not the generative model's (forward_kl.with_encoder)


def model_fingerprint(model: StructuredVAE) -> str:
    """A digest of what the sleep phase's simulations depend on: every state entry but the
    encoder's (decoder, prior, feature statistics), the prediction, the latent size and the
    scenario's settings. Not the observation noise: the files hold noise-free predictions, and the
    training adds the model's own noise to them."""
    h = hashlib.sha256()
    cfg = model.config
    meta = {"prediction": cfg.prediction, "prediction_horizon": cfg.prediction_horizon, "latent_dim": cfg.latent_dim,
            "decoder": cfg.decoder, "scenario": model.scenario.config()}
    h.update(json.dumps(meta, sort_keys=True, default=str).encode())
    for name, t in sorted(model.state_dict().items()):
        if not name.startswith(ENCODER_PREFIXES):
            h.update(name.encode())
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def data_fingerprint(data: WindowDataset) -> str:
    """A digest of the training rows a simulation's start state and known parameters come from."""
    h = hashlib.sha256()
    for a in (data.before, data.theta):
        a = np.ascontiguousarray(a)
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_simulations(path: str | Path, sims: dict, model: StructuredVAE, data: WindowDataset,
                     seed: int | None = None) -> Path:
    """Keep ``forward_kl.simulate``'s output ``sims`` of ``model`` on ``data`` (its rows index
    ``data``) at ``path`` (``.npz``), with the ``seed`` of the generator they were drawn from
    (``None``: not known); returns the path written. The file appears whole or not at all."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    with tmp.open("wb") as f:
        np.savez(f, **{k: sims[k].numpy() for k in FIELDS}, model=np.array(model_fingerprint(model)),
                 data=np.array(data_fingerprint(data)), seed=np.array(-1 if seed is None else int(seed)))
    os.replace(tmp, path)
    return path


def _read(path) -> dict:
    try:
        f = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path}: not a file of sleep simulations ({e!r})") from None
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not a file of sleep simulations (an array, not an .npz of fields)")
    with f:
        need = set(FIELDS) | {"model", "data"}
        if not need <= set(f.files):
            raise ValueError(f"{path}: not a file of sleep simulations (fields {sorted(f.files)}, expected {sorted(need)})")
        out = {k: f[k] for k in (*need, "seed") if k in f.files}
    return out


def load_simulations(paths, model: StructuredVAE, data: WindowDataset) -> dict:
    """The simulations of one file or several (``save_simulations``), pooled in the given order,
    as ``forward_kl.simulate`` returns them, and ``seeds``: each file's seed (``None`` where not
    recorded). Raises ``ValueError`` for a file that is not such a file, whose shapes or types
    disagree, that was made with another generative model or training split, that repeats
    another file's seed, or whose latents another file already holds."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if not paths:
        raise ValueError("no simulation files given")
    want_model, want_data = model_fingerprint(model), data_fingerprint(data)
    sc = model.scenario
    parts, seen, seeds, file_seeds = [], {}, {}, []
    for path in paths:
        f = _read(path)
        if str(f["model"]) != want_model:
            raise ValueError(f"{path}: simulated with another generative model (decoder, prior, features or "
                             f"prediction) than --model's")
        if str(f["data"]) != want_data:
            raise ValueError(f"{path}: its rows are of another training split than --dataset's")
        part = {k: torch.as_tensor(f[k]) for k in FIELDS}
        n = len(part["z"])
        shapes = {"z": (n, model.config.latent_dim), "mean": (n, sc.window, sc.feature_dim), "converged": (n,),
                  "rows": (n,)}
        bad = {k: tuple(part[k].shape) for k in FIELDS if tuple(part[k].shape) != shapes[k]}
        if bad:
            raise ValueError(f"{path}: shapes {bad}, expected {shapes}")
        rows, conv = part["rows"], part["converged"]
        if conv.dtype != torch.bool or rows.is_floating_point() or rows.dtype == torch.bool:
            raise ValueError(f"{path}: converged must be booleans and rows integers, got {conv.dtype} and {rows.dtype}")
        if n and not (int(rows.min()) >= 0 and int(rows.max()) < len(data)):
            raise ValueError(f"{path}: rows must index the {len(data)} training rows, got {int(rows.min())}..{int(rows.max())}")
        if not (torch.isfinite(part["z"]).all() and torch.isfinite(part["mean"][conv]).all()):
            raise ValueError(f"{path}: non-finite latents, or non-finite windows of converged solves")
        seed = int(f["seed"]) if "seed" in f and int(f["seed"]) >= 0 else None
        if seed is not None and seed in seeds:
            raise ValueError(f"{path} was simulated under seed {seed}, as {seeds[seed]} was: give each shard its own --seed")
        key = hashlib.sha256(part["z"].numpy().tobytes()).hexdigest()
        if key in seen:
            raise ValueError(f"{path} holds the same simulations as {seen[key]}: give each shard its own --seed")
        seen[key] = path
        if seed is not None:
            seeds[seed] = path
        part["rows"] = rows.long()
        parts.append(part)
        file_seeds.append(seed)
    out = {k: torch.cat([p[k] for p in parts]) for k in FIELDS}
    out["seeds"] = file_seeds
    return out


SUMMED = ("episodes", "windows", "fallback_steps", "episodes_with_fallbacks", "seconds")  #: summary entries pooled shards add up


def windows_as_simulations(model: StructuredVAE, data: WindowDataset, z: Tensor) -> dict:
    """Noise-free windows ``data`` with each row's latent ``z (N, latent)`` in ``forward_kl.simulate``'s
    form: the z-scored windows as ``mean``, ``converged`` where they are finite, ``rows`` indexing ``data``."""
    mean = model.normalize(torch.as_tensor(data.windows, dtype=model.feature_mean.dtype))
    return {"z": z.to(model.feature_mean.dtype), "mean": mean, "converged": torch.isfinite(mean).flatten(1).all(-1),
            "rows": torch.arange(len(data))}


@torch.no_grad()
def simulate_episodes(model: StructuredVAE, episodes: int, seed: int,
                      generator: torch.Generator) -> tuple[WindowDataset, dict, dict]:
    """The sleep phase's joint drawn as the data were made: ``episodes`` closed-loop episodes of
    ``model``'s scenario (``datasets.generate_episodes`` under ``seed``: the known parameters and
    initial states drawn by the scenario), each played with the hidden parameters decoded from
    latents ``z ~ p(z)`` (from ``generator``), sliced into every window.

    The window simulations (``forward_kl.simulate``) pair each prior draw with the start state of
    a random training window, so their start states say nothing about the hidden parameters. Here
    each window's start state is where its episode's own play brought the players, as in the data,
    where it says much about them: an encoder trained on these windows learns the posterior given
    the window and what its start state implies under the model's prior. Measured (the docs' research log,
    "Whose miscalibration is it?" and "Thirty held-out episodes"): with 1000-1230 episodes such an
    encoder covers the truth no better than the window simulations' on the 2-player intersection,
    and worse on the 4-player one, where it overfits the episodes' few distinct parameter draws
    (one per episode, against one per window simulation). With 2500-6250 4-player episodes
    (``save_episode_simulations`` shards) it no longer overfits, is sharper than the window
    encoder and as calibrated on held-out episodes. The players play the scenario's game, not the
    model's prediction.

    Returns the windows (a dataset whose episodes are all training ones), the simulations of
    ``forward_kl.simulate``'s form with ``rows`` indexing that dataset (z-scored noise-free
    windows, all ``converged``), and a summary (episodes, windows, fallback steps, seconds)."""
    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    sc = model.scenario
    t0 = time.perf_counter()
    z = model.draw_prior_latents(generator, episodes, 1)[:, 0].to(model.feature_mean.dtype)
    states, theta, modes, fb = generate_episodes(sc, episodes, seed, progress=False, hidden=model.decode(z).double().numpy())
    data = slice_windows(sc, states, theta, modes, episodes)
    sims = windows_as_simulations(model, data, z[torch.as_tensor(data.episode)])
    summary = {"episodes": episodes, "windows": len(data), "fallback_steps": int(fb.sum()),
               "episodes_with_fallbacks": int((fb > 0).sum()), "seconds": time.perf_counter() - t0}
    return data, sims, summary


def save_episode_simulations(path: str | Path, data: WindowDataset, sims: dict, model: StructuredVAE,
                             seed: int, summary: dict | None = None) -> Path:
    """Keep ``simulate_episodes``' output (``data``, ``sims``) of ``model`` under ``seed`` at
    ``path`` (``.npz``): the windows as a window dataset (``WindowDataset.save``'s fields) plus
    each window's latent, the seed, the generative model's fingerprint and the summary (JSON).
    Returns the path written; the file appears whole or not at all."""
    path = Path(path)
    if not path.name.endswith(".npz"):
        raise ValueError(f"episode simulations are written to an .npz, got {path}")
    if len(sims["z"]) != len(data):
        raise ValueError(f"sims hold {len(sims['z'])} latents for {len(data)} windows")
    tmp = data.save(path.with_name(path.stem + ".partial.npz"),
                    extra={"z": sims["z"].numpy(), "model": np.array(model_fingerprint(model)), "seed": np.array(int(seed)),
                           "summary": np.array(json.dumps(summary or {}))})
    os.replace(tmp, path)
    return path


def load_episode_simulations(paths, model: StructuredVAE) -> tuple[WindowDataset, dict, dict]:
    """The episode simulations of one file or several (``save_episode_simulations``), pooled in
    the given order as ``simulate_episodes`` returns them: the windows (episodes renumbered
    across files, all training ones), the simulations with ``rows`` indexing them, and a summary
    (episodes, windows, fallback steps and seconds summed; the files' seeds). Raises
    ``ValueError`` for a file that is not such a file, of another scenario or generative model,
    that repeats another file's seed, or whose episodes' truths come from another prior than
    another file's (the summary's ``prior``: the model's unless a diagnosis says otherwise)."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if not paths:
        raise ValueError("no episode simulation files given")
    sc, want = model.scenario, model_fingerprint(model)
    parts, seeds, total = [], {}, dict.fromkeys(SUMMED, 0)
    for path in paths:
        data = WindowDataset.load(path, sc)
        with np.load(path, allow_pickle=False) as f:
            missing = sorted({"z", "model", "seed", "summary"} - set(f.files))
            if missing:
                raise ValueError(f"{path}: not a file of episode simulations (missing field(s) {missing})")
            z, fp, seed, summary = f["z"], str(f["model"]), int(f["seed"]), json.loads(str(f["summary"]))
        if fp != want:
            raise ValueError(f"{path}: simulated with another generative model (decoder, prior, features or "
                             f"prediction) than the model given")
        if z.shape != (len(data), model.config.latent_dim) or not np.isfinite(z).all():
            raise ValueError(f"{path}: field 'z' must be finite of shape {(len(data), model.config.latent_dim)}, "
                             f"found {z.shape}")
        if seed in seeds:
            raise ValueError(f"{path} was simulated under seed {seed}, as {seeds[seed]} was: give each shard its own --seed")
        seeds[seed] = path
        prior = summary.get("prior", "model")
        if total.setdefault("prior", prior) != prior:
            raise ValueError(f"{path}: its truths are from the {prior} prior, another file's from the {total['prior']} prior")
        for k in SUMMED:
            total[k] += summary.get(k, 0)
        parts.append((data, z))
    offsets = np.cumsum([0] + [int(d.episode.max()) + 1 if len(d) else 0 for d, _ in parts])
    cat = lambda name: np.concatenate([getattr(d, name) for d, _ in parts])  # noqa: E731
    episode = np.concatenate([d.episode + o for (d, _), o in zip(parts, offsets)])
    first = parts[0][0]
    data = WindowDataset(cat("windows"), cat("before"), cat("theta"), cat("modes"), episode, cat("start"), first.config,
                         int(offsets[-1]), first.feature_names)
    sims = windows_as_simulations(model, data, torch.as_tensor(np.concatenate([z for _, z in parts])))
    total.update(seeds=list(seeds), files=[str(p) for p in paths])
    return data, sims, total
