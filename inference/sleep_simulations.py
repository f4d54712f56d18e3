"""The sleep phase's simulations kept on disk, so that they can be made in shards.

``forward_kl.simulate`` costs one game solve per simulated window, and under the closed-loop
prediction a window is a whole receding-horizon replay (15 solves). On the 4-player scenario
20,000 of them are over an hour of one core, so they are made by several processes (one per
core, each its own seed) and pooled for one training run:

    forward_kl --model M --dataset D --simulations 10000 --seed 1 --save-simulations runs/s1.npz --simulate-only
    forward_kl --model M --dataset D --seed 2 ... --save-simulations runs/s2.npz --simulate-only
    forward_kl --model M --dataset D --from-simulations runs/s1.npz runs/s2.npz --out runs/sleep

A file holds numbers and two strings only (loaded without pickle): the latents, the noise-free
predicted windows, which solves converged, the training rows whose start states they used, and
two fingerprints, one of the generative model (everything but the encoder) and one of the
training split. Pooling refuses files of another model or split, since their windows would not
be draws of this model's joint, and files that hold the same simulations twice.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset

from .vae import StructuredVAE

Tensor = torch.Tensor

FIELDS = ("z", "mean", "converged", "rows")
ENCODER_PREFIXES = ("encoder.", "context_")  #: state entries that are the encoder's, not the generative model's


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


def save_simulations(path: str | Path, sims: dict, model: StructuredVAE, data: WindowDataset) -> Path:
    """Keep ``forward_kl.simulate``'s output ``sims`` of ``model`` on ``data`` (its rows index
    ``data``) at ``path`` (``.npz``); returns the path written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        np.savez(f, **{k: sims[k].numpy() for k in FIELDS}, model=np.array(model_fingerprint(model)),
                 data=np.array(data_fingerprint(data)))
    return path


def load_simulations(paths, model: StructuredVAE, data: WindowDataset) -> dict:
    """The simulations of one file or several (``save_simulations``), pooled in the given order,
    as ``forward_kl.simulate`` returns them. Raises ``ValueError`` for a file that is not such
    a file, whose shapes disagree, that was made with another generative model or training
    split, or whose latents another file already holds (two shards under one seed)."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if not paths:
        raise ValueError("no simulation files given")
    want_model, want_data = model_fingerprint(model), data_fingerprint(data)
    sc = model.scenario
    parts, seen = [], {}
    for path in paths:
        with np.load(path, allow_pickle=False) as f:
            need = set(FIELDS) | {"model", "data"}
            if not need <= set(f.files):
                raise ValueError(f"{path}: not a file of sleep simulations (fields {sorted(f.files)}, "
                                 f"expected {sorted(need)})")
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
        rows_ok = n == 0 or (int(part["rows"].min()) >= 0 and int(part["rows"].max()) < len(data))
        if part["converged"].dtype != torch.bool or not rows_ok:
            raise ValueError(f"{path}: converged must be booleans and rows indices of the {len(data)} training rows")
        key = hashlib.sha256(part["z"].numpy().tobytes()).hexdigest()
        if key in seen:
            raise ValueError(f"{path} holds the same simulations as {seen[key]}: give each shard its own --seed")
        seen[key] = path
        parts.append(part)
    return {k: torch.cat([p[k] for p in parts]) for k in FIELDS}
