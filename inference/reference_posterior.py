"""The report's reference posteriors, and which windows it draws.

- ``importance_posterior``: the reference, by importance sampling of the scenario's true prior
  (one batched game solve per draw, weighted by the model's own observation model);
- ``learned_prior_posterior``: the model's exact posterior under its own learned prior, the same
  way (the best an encoder of this model can do);
- ``cached_reference``: a reference kept on disk under a key of what it depends on
  (``reference_key``), read back without pickles; ``fill_reference_cache`` computes one alone;
- ``report_windows``, ``reference_windows``: the report's held-out windows and the ones that get
  a reference, drawn from the report's seeded stream in that order.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.envs.datasets import WindowDataset

from .checkpoints import load_model
from .refinement import log_likelihood


def importance_posterior(model, data: WindowDataset, idx: np.ndarray, n: int, rng: np.random.Generator, batch: int = 4096):
    """Weighted samples ``(B, n, h)``, weights ``(B, n)`` of the reference posterior: ``n`` draws
    of the scenario's true prior per window, weighted by the model's own observation model
    (``refinement.log_likelihood``: its prediction horizon, its likelihood variance), all the
    windows' games solved together in calls of ``batch``."""
    sc = model.scenario
    cand = torch.stack([torch.as_tensor(sc.hidden(sc.sample_parameters(rng, n)[0])) for _ in idx])
    known = sc.known_parameters(torch.as_tensor(data.theta[idx]))
    logw = log_likelihood(model, cand, torch.as_tensor(data.windows[idx]), torch.as_tensor(data.before[idx]), known, batch)
    return cand, torch.softmax(logw, -1)


def reference_key(model, dataset: str, seed: int, windows: int, is_windows: int, is_samples: int) -> dict:
    """What the reference posterior of ``build_report`` depends on: the dataset's bytes, the
    windows drawn (seed and counts) and the model's observation model (prediction horizon,
    likelihood variance, feature normalization). Two models that agree on these have the same
    reference, whatever their priors and encoders."""
    c = model.config
    return {"format": 1, "scenario": model.scenario.name, "dataset_sha256": hashlib.sha256(Path(dataset).read_bytes()).hexdigest(),
            "seed": seed, "windows": windows, "is_windows": is_windows, "is_samples": is_samples,
            "prediction_horizon": c.prediction_horizon if c.prediction == "open_loop" else 0, "likelihood_variance": c.likelihood_variance,
            "feature_mean": model.feature_mean.tolist(), "feature_std": model.feature_std.tolist(),
            # the open-loop prediction's keys are those of the references cached before it had a name
            **({"prediction": c.prediction} if c.prediction != "open_loop" else {}),
            **({"outlier_share": c.outlier_share, "outlier_variance": c.outlier_variance} if c.outlier_share else {})}


def reference_path(cache: str | Path, key: dict) -> Path:
    """The file of the reference with ``key`` in the folder ``cache``."""
    return Path(cache) / f"reference_{hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]}.npz"


def cached_reference(cache: str | Path | None, key: dict | None, compute) -> tuple[torch.Tensor, torch.Tensor]:
    """``compute()``'s reference samples and weights, kept in ``cache`` (a folder; ``None``: no
    cache) as ``reference_<hash of key>.npz``: read back (numbers only, no pickles) when that file
    exists, after checking its stored key is ``key``; written otherwise. Without a cache no key
    is needed (``reference_key`` reads the whole dataset to hash it)."""
    if cache is None:
        return compute()
    text = json.dumps(key, sort_keys=True)
    path = reference_path(cache, key)
    if path.exists():
        with np.load(path, allow_pickle=False) as f:
            if set(f.files) != {"key", "samples", "weights"} or json.loads(str(f["key"])) != key:
                raise ValueError(f"{path}: not the reference of this report (a different key or fields {sorted(f.files)}); "
                                 f"remove it or use another --reference-cache")
            return torch.as_tensor(f["samples"]), torch.as_tensor(f["weights"])
    samples, weights = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, key=np.array(text), samples=samples.numpy(), weights=weights.numpy())
    tmp.replace(path)
    return samples, weights


def learned_prior_posterior(model, data: WindowDataset, idx: np.ndarray, n: int, generator: torch.Generator,
                            batch: int = 4096):
    """Weighted samples ``(B, n, h)`` and weights ``(B, n)`` of the model's exact posterior under
    its own learned prior: ``n`` decoded ``z ~ N(0, I)`` per window, weighted by the model's
    observation model (``refinement.log_likelihood``)."""
    sc = model.scenario
    with torch.no_grad():
        cand = model.decode(model.draw_prior_latents(generator, len(idx), n)).double()
    known = sc.known_parameters(torch.as_tensor(data.theta[idx]))
    logw = log_likelihood(model, cand, torch.as_tensor(data.windows[idx]), torch.as_tensor(data.before[idx]), known, batch)
    return cand, torch.softmax(logw, -1)


def report_windows(data: WindowDataset, windows: int, seed: int) -> tuple[np.random.Generator, WindowDataset]:
    """The report's random stream and its ``windows`` held-out windows of ``data`` (its
    validation split; all of it when the split is empty), drawn first from that stream."""
    _, val = data.split()
    if len(val) == 0:
        val = data
    rng = np.random.default_rng(seed)
    return rng, val.subset(np.sort(rng.choice(len(val), min(windows, len(val)), replace=False)))


def reference_windows(rng: np.random.Generator, n: int, is_windows: int) -> np.ndarray:
    """Which of the report's ``n`` windows get the importance-sampling reference (the stream's next draw)."""
    return np.sort(rng.choice(n, min(is_windows, n), replace=False))


def fill_reference_cache(model_path: str, dataset: str, reference_cache: str | Path, windows: int = 500,
                         is_windows: int = 40, is_samples: int = 2000, seed: int = 0) -> Path:
    """Compute (or check) the reference posterior that ``build_report`` with the same arguments
    would use, and keep it in ``reference_cache`` (``cached_reference``), without the rest of the
    report: the same draws, so a later report reads it instead of solving. Returns its file."""
    data = WindowDataset.load(dataset)
    model = load_model(model_path)
    model.scenario.check_config(data.config, what=f"dataset {dataset}")
    if is_windows < 1:
        raise ValueError(f"is_windows must be >= 1 for a reference, got {is_windows}")
    rng, sub = report_windows(data, windows, seed)
    j = reference_windows(rng, len(sub), is_windows)
    key = reference_key(model, dataset, seed, windows, is_windows, is_samples)
    cached_reference(reference_cache, key, lambda: importance_posterior(model, sub, j, is_samples, rng))
    return reference_path(reference_cache, key)
