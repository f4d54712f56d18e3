"""A round's candidates of the empirical-Bayes fit, kept on disk, and EM on them without solving.

``empirical_prior.fit_empirical_prior`` (``candidates_out``) keeps each round's candidate
latents, their proposal and observation log densities, the dataset rows of each unit's windows
and the fit EM started from (``save_candidates``; numbers and one string, loaded without
pickle). ``pool_candidates`` pools one or several such files, e.g. shards of a round run as separate
processes, and ``refit_from_candidates`` runs EM again on them.
"""
from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import torch

from ..vae import PREDICTIONS, StructuredVAE
from .prior_em import em_fit, median_effective_sample_size
from .prior_factors import Factors

Tensor = torch.Tensor


def window_digests(windows: Tensor, units: int) -> np.ndarray:
    """One 63-bit digest per unit of the windows its log-likelihoods were scored on
    (``windows (units * P, ...)``, unit ``n``'s rows ``n P .. n P + P - 1``, as scored: with any
    noise added), so that a merge can tell the same windows from another noise draw of them."""
    per_unit = windows.detach().to(torch.float64).reshape(units, -1).contiguous().numpy()
    return np.array([int.from_bytes(hashlib.blake2b(u.tobytes(), digest_size=8).digest(), "little") >> 1
                     for u in per_unit], dtype=np.int64)


def save_candidates(path: Path, z: Tensor, log_r: Tensor, log_lik: Tensor, rows: np.ndarray,
                    start: tuple[Tensor, Tensor, Tensor], prediction: str = "open_loop",
                    digests: np.ndarray | None = None) -> None:
    """Keep one round's candidates ``z (N, S, h)``, their proposal and observation log densities
    ``(N, S)``, the dataset rows of each unit's windows ``(N, P)``, EM's start, the
    observation model's prediction the log-likelihoods are of and, where given, each unit's
    ``window_digests`` (numbers and one string only)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    extra = {} if digests is None else {"window_digests": np.asarray(digests, dtype=np.int64)}
    np.savez(path, z=z.numpy(), log_r=log_r.numpy(), log_lik=log_lik.numpy(), rows=np.asarray(rows),
             start_log_weights=start[0].numpy(), start_means=start[1].numpy(), start_stds=start[2].numpy(),
             prediction=np.array(prediction), **extra)


def load_candidates(path: str | Path) -> dict:
    """A round's candidates as ``save_candidates`` kept them (tensors, as saved), their
    ``prediction`` (a string; ``"open_loop"`` for files kept before it was recorded) and
    ``window_digests`` (``None`` for files kept before they were recorded)."""
    with np.load(path, allow_pickle=False) as f:
        need = {"z", "log_r", "log_lik", "rows", "start_log_weights", "start_means", "start_stds"}
        if not need <= set(f.files):
            raise ValueError(f"{path}: not a round's candidates (fields {sorted(f.files)}, expected {sorted(need)})")
        out = {k: torch.as_tensor(f[k]) for k in need}
        prediction = str(f["prediction"]) if "prediction" in f.files else "open_loop"
        out["window_digests"] = np.asarray(f["window_digests"]) if "window_digests" in f.files else None
    if prediction not in PREDICTIONS:
        raise ValueError(f"{path}: prediction {prediction!r} is not one of {PREDICTIONS}")
    out["prediction"] = prediction
    n, s, _ = out["z"].shape
    digests = out["window_digests"]
    if out["log_r"].shape != (n, s) or out["log_lik"].shape != (n, s) or len(out["rows"]) != n or \
            (digests is not None and digests.shape != (n,)):
        raise ValueError(f"{path}: inconsistent shapes "
                         f"{[(k, tuple(v.shape)) for k, v in out.items() if hasattr(v, 'shape')]}")
    return out


def pool_candidates(model: StructuredVAE, paths, merge_repeated: bool = False) -> dict:
    """The candidates of one or several ``save_candidates`` files for ``model``'s latent space,
    their units pooled: ``z (N, S, h)``, ``log_r`` and ``log_lik (N, S)``, EM's ``start`` (the
    first file's) and the counts of the pooling. A unit whose windows an earlier file already
    holds is dropped, or with ``merge_repeated`` its candidates join that unit's (units with fewer
    candidates are then padded with weight-0 ones: ``log_lik`` ``-inf``)."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    K, h = len(model.prior_log_weights), model.config.latent_dim
    units: dict[tuple, list] = {}  # unit (its windows' rows) -> [(z, log_r, log_lik) per file holding it]
    scored: dict[tuple, tuple] = {}  # unit -> (its windows' digest or None, the first file holding it)
    files, dropped, merged, unchecked = [], 0, 0, 0
    for path in paths:
        c = load_candidates(path)
        if c["z"].shape[-1] != h or c["start_means"].shape != (K, h):
            raise ValueError(f"{path}: candidates of a {c['z'].shape[-1]}-D latent with {len(c['start_means'])} components, "
                             f"the model has {h} and {K}")
        if c["prediction"] != model.config.prediction:
            raise ValueError(f"{path}: log-likelihoods of the {c['prediction']} prediction, the model's is "
                             f"{model.config.prediction} (--prediction)")
        if files and not merge_repeated and c["z"].shape[1:] != files[0]["z"].shape[1:]:
            raise ValueError(f"{path}: {tuple(c['z'].shape[1:])} candidates per unit, {paths[0]} has "
                             f"{tuple(files[0]['z'].shape[1:])} (--merge-repeated pools units of any count)")
        digests = c["window_digests"]
        for n, row in enumerate(c["rows"].tolist()):
            key = tuple(row)
            digest = None if digests is None else int(digests[n])
            if key in units and not merge_repeated:
                dropped += 1
                continue
            if key in units:
                seen, first = scored[key]
                if seen is not None and digest is not None and seen != digest:
                    raise ValueError(f"{path}: the unit of dataset rows {list(key)} was scored on other windows than in "
                                     f"{first} (another noise draw: --noisy-windows rounds each add their own), so their "
                                     f"candidates' likelihoods are of different data and do not merge (--merge-repeated)")
                merged += 1
                unchecked += seen is None or digest is None
                if seen is None and digest is not None:  # later files check against the first digest kept
                    scored[key] = (digest, path)
            else:
                scored[key] = (digest, path)
            units.setdefault(key, []).append((c["z"][n], c["log_r"][n], c["log_lik"][n]))
        files.append(c)
    S = max(sum(len(p[0]) for p in parts) for parts in units.values())

    def padded(parts, i, fill):
        x = torch.cat([p[i] for p in parts])
        pad = S - len(x)
        return torch.cat([x, torch.full((pad, *x.shape[1:]), fill, dtype=x.dtype)]) if pad else x

    keys = ("start_log_weights", "start_means", "start_stds")
    return {"z": torch.stack([padded(p, 0, 0.0) for p in units.values()]),
            "log_r": torch.stack([padded(p, 1, 0.0) for p in units.values()]),
            "log_lik": torch.stack([padded(p, 2, -math.inf) for p in units.values()]),
            "start": tuple(files[0][k] for k in keys),
            "files_with_another_start": sum(not all(torch.equal(c[k], files[0][k]) for k in keys) for c in files[1:]),
            "duplicate_units_dropped": dropped, "repeated_units_merged": merged,
            "repeated_units_merged_unchecked": unchecked}


def refit_from_candidates(model: StructuredVAE, paths, iterations: int, std_floor: float = 1e-3,
                          merge_repeated: bool = False, factors: Factors | None = None) -> dict:
    """Set ``model``'s mixture prior to EM's fit (``iterations`` from the first file's start) on
    kept rounds' candidates (``save_candidates``; one path or several, e.g. shards of a round run
    as separate processes: their units pooled by ``pool_candidates``). A unit whose windows an
    earlier file already holds is dropped, or with ``merge_repeated`` (e.g. two rounds over the
    same episodes) its candidates join that unit's: the unit's estimate is then the
    candidate-count weighted mean of the files' estimates, each under its own proposal. Each
    candidate's importance weight uses its own proposal density ``log_r`` only, so files proposed
    from different fits (or whose EM started from different fits) pool as they are; the start is
    where EM begins. Returns the record of the refit, with the units' median effective sample
    size under the fit (padding excluded). ``factors``: a prior factored over blocks of
    coordinates (``prior_factors``; EM from the tied start, keeping the ties)."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    c = pool_candidates(model, paths, merge_repeated)
    z, log_r, ll, start = c["z"], c["log_r"], c["log_lik"], c["start"]
    fit, trace = em_fit(z, log_r, ll, start, iterations, std_floor, factors)
    ess = median_effective_sample_size(z, log_r, ll, fit)
    model.set_latent_prior(*fit)
    return {"from_candidates": [str(p) for p in paths], "iterations": iterations,
            "files_with_another_start": c["files_with_another_start"], "episodes": int(z.shape[0]),
            **{k: c[k] for k in ("duplicate_units_dropped", "repeated_units_merged", "repeated_units_merged_unchecked")},
            "candidates": int(z.shape[1]), "median_effective_sample_size": ess,
            "factors": None if factors is None else [list(b) for b in factors.blocks],
            "em_trace": trace[:: max(1, len(trace) // 10)],
            "prior": {"weights": fit[0].exp().tolist(), "means": fit[1].tolist(), "stds": fit[2].tolist()}}
