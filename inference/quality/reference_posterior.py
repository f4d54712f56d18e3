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

from ..checkpoints import load_model
from ..refinement import log_likelihood

#: a reference by modes: the share of its draws allocated by the prior's mode weights
MODE_DEFENSIVE = 0.2


def importance_posterior(model, data: WindowDataset, idx: np.ndarray, n: int, rng: np.random.Generator, batch: int = 4096,
                         mode_probs: np.ndarray | None = None, defensive: float = MODE_DEFENSIVE):
    """Weighted samples ``(B, n, h)``, weights ``(B, n)`` of the reference posterior: the
    scenario's true prior times the model's own observation model (``refinement.log_likelihood``:
    its prediction, its likelihood variance), all the windows' games solved together in calls of
    ``batch``. The ``n`` draws per window are the true prior's, or with ``mode_probs (B, K)`` (a
    guess of each window's posterior mass per mode, e.g. the amortized posterior's,
    ``posterior_metrics.mode_mass``) the true prior's within modes drawn from ``a = (1 -
    defensive) mode_probs + defensive mode_weights``: the same target with the draws where the posterior is, each weighed by the ratio of
    the prior's mixture to the allocation's, ``sum_k w_k p_k(theta) / sum_k a_k p_k(theta)``, with
    each mode's component ``p_k`` from the scenario's Gaussian summaries
    (``Scenario.mode_log_densities``). Where the modes are separate, as in every scenario here,
    that is ``w_m / a_m`` for a draw of mode ``m`` whatever the summaries; only in an overlap
    (the highway: about 2.5e-5 of draws) do they count."""
    sc = model.scenario
    B = len(idx)
    if mode_probs is None:
        cand = torch.stack([torch.as_tensor(sc.hidden(sc.sample_parameters(rng, n)[0])) for _ in idx])
        log_ratio = torch.zeros(B, n, dtype=torch.float64)
    else:
        prior_w = np.asarray(sc.mode_weights, dtype=np.float64)
        probs = np.asarray(mode_probs, dtype=np.float64)
        if probs.shape != (B, len(prior_w)) or not np.isfinite(probs).all() or (probs < 0).any():
            raise ValueError(f"mode_probs must be finite and >= 0 of shape ({B}, {len(prior_w)}), got {probs.shape}")
        if not 0 < defensive <= 1:
            raise ValueError(f"defensive must be in (0, 1], got {defensive}")
        total = probs.sum(-1, keepdims=True)
        if (total <= 0).any():
            raise ValueError("every window's mode_probs must have a positive sum")
        a = (1 - defensive) * probs / total + defensive * prior_w  # (B, K), rows sum to 1
        # every window's modes by the inverse of its allocation's distribution, then all draws at once
        modes = (rng.random((B, n))[..., None] >= np.cumsum(a, -1)[:, None, :-1]).sum(-1)
        theta, _ = sc.sample_parameters(rng, B * n, modes=modes.reshape(-1))
        dens = sc.mode_log_densities(theta).reshape(B, n, -1)
        with np.errstate(divide="ignore"):
            log_ratio = (np.logaddexp.reduce(np.log(prior_w) + dens, -1)
                         - np.logaddexp.reduce(np.log(a)[:, None, :] + dens, -1))
        cand, log_ratio = torch.as_tensor(sc.hidden(theta)).reshape(B, n, -1), torch.as_tensor(log_ratio)
    known = sc.known_parameters(torch.as_tensor(data.theta[idx]))
    logw = log_likelihood(model, cand, torch.as_tensor(data.windows[idx]), torch.as_tensor(data.before[idx]), known, batch)
    return cand, torch.softmax(logw + log_ratio, -1)


#: the reference's proposals (``build_report(reference_proposal=)``): the true prior's draws, or
#: its draws within modes allocated by the model's amortized posterior (``importance_posterior``)
REFERENCE_PROPOSALS = ("prior", "modes")


def reference_mode_probs(model, data: WindowDataset, idx: np.ndarray, seed: int, samples: int = 1000) -> np.ndarray:
    """The model's amortized posterior mass per mode ``(B, K)`` on the windows ``idx`` of
    ``data`` (``samples`` draws each from a generator of its own, seeded ``seed``): where a
    reference by modes puts its draws (``importance_posterior(mode_probs=)``)."""
    from ..belief import Belief
    from .posterior_metrics import mode_mass

    sc = model.scenario
    post = Belief(model, samples).posterior_samples(
        torch.as_tensor(data.windows[idx], dtype=torch.float32), generator=torch.Generator().manual_seed(seed),
        before=torch.as_tensor(data.before[idx]), theta_known=sc.known_parameters(torch.as_tensor(data.theta[idx])))
    return mode_mass(sc, post.double(), data.theta[idx])


def reference_key(model, dataset: str, seed: int, windows: int, is_windows: int, is_samples: int,
                  mode_probs: np.ndarray | None = None, defensive: float = MODE_DEFENSIVE) -> dict:
    """What the reference posterior of ``build_report`` depends on: the dataset's bytes, the
    windows drawn (seed and counts) and the model's observation model (prediction horizon,
    likelihood variance, feature normalization). Two models that agree on these have the same
    plain reference, whatever their priors and encoders. A reference by modes also depends on
    its draws' allocation (``mode_probs``, hashed, and ``defensive``), which comes from a model's
    own posterior: each model has its own."""
    c = model.config
    return {"format": 1, "scenario": model.scenario.name, "dataset_sha256": hashlib.sha256(Path(dataset).read_bytes()).hexdigest(),
            "seed": seed, "windows": windows, "is_windows": is_windows, "is_samples": is_samples,
            "prediction_horizon": c.prediction_horizon if c.prediction == "open_loop" else 0, "likelihood_variance": c.likelihood_variance,
            "feature_mean": model.feature_mean.tolist(), "feature_std": model.feature_std.tolist(),
            # the open-loop prediction's keys are those of the references cached before it had a name
            **({"prediction": c.prediction} if c.prediction != "open_loop" else {}),
            **({"outlier_share": c.outlier_share, "outlier_variance": c.outlier_variance} if c.outlier_share else {}),
            **({"feature_variances": list(c.feature_variances)} if c.feature_variances else {}),
            **({"proposal": "modes", "defensive": defensive,
                "mode_probs_sha256": hashlib.sha256(np.ascontiguousarray(mode_probs, dtype=np.float64).tobytes()).hexdigest()}
               if mode_probs is not None else {})}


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
                         is_windows: int = 40, is_samples: int = 2000, seed: int = 0, reference_proposal: str = "prior") -> Path:
    """Compute (or check) the reference posterior that ``build_report`` with the same arguments
    would use, and keep it in ``reference_cache`` (``cached_reference``), without the rest of the
    report: the same draws, so a later report reads it instead of solving. Returns its file."""
    data = WindowDataset.load(dataset)
    model = load_model(model_path)
    model.scenario.check_config(data.config, what=f"dataset {dataset}")
    if is_windows < 1:
        raise ValueError(f"is_windows must be >= 1 for a reference, got {is_windows}")
    if reference_proposal not in REFERENCE_PROPOSALS:
        raise ValueError(f"reference_proposal must be one of {REFERENCE_PROPOSALS}, got {reference_proposal!r}")
    rng, sub = report_windows(data, windows, seed)
    j = reference_windows(rng, len(sub), is_windows)
    probs = reference_mode_probs(model, sub, j, seed + 2) if reference_proposal == "modes" else None
    key = reference_key(model, dataset, seed, windows, is_windows, is_samples, probs)
    cached_reference(reference_cache, key, lambda: importance_posterior(model, sub, j, is_samples, rng, mode_probs=probs))
    return reference_path(reference_cache, key)
