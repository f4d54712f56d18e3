"""A learned prior against the scenario's true prior, from samples of both.

- ``prior_summary``: per mode (``Scenario.mode_names``; samples labelled by
  ``Scenario.mode_of``), its weight and the mean of the hidden parameters within it;
- ``per_human_summary``: for scenarios of several humans (joint modes named ``"a/b/c"``, one
  part per human: the 4-player intersection), per human and per own mode, the weight, the
  mean and the spread of that human's hidden parameters (the ``k``-th of equal slices of the
  hidden vector), and the largest error of that mean.
"""
from __future__ import annotations

import numpy as np
import torch

from ..belief import Belief


def _draws(belief: Belief, scenario, n: int, seed: int):
    """Learned-prior hidden parameters ``(n, h)``, their joint modes, and ``n`` true-prior draws'
    hidden parameters and modes."""
    rng = np.random.default_rng(seed)
    learned = belief.prior_samples(n, torch.Generator().manual_seed(seed)).double().numpy()
    theta, true_modes = scenario.sample_parameters(rng, n)
    modes = scenario.mode_of(scenario.with_hidden(torch.as_tensor(theta, dtype=torch.float64), torch.as_tensor(learned)).numpy())
    return learned, np.asarray(modes), np.asarray(scenario.hidden(theta)), np.asarray(true_modes)


def prior_summary(belief: Belief, scenario, n: int = 20000, seed: int = 0) -> dict:
    """The learned prior against the true one: per mode, its weight and the mean of the hidden
    parameters (learned-prior samples labelled with ``scenario.mode_of``)."""
    learned, modes, true_hidden, true_modes = _draws(belief, scenario, n, seed)
    out = {}
    for k, name in enumerate(scenario.mode_names):
        lm, tm = modes == k, true_modes == k
        out[name] = {"weight": float(lm.mean()), "true_weight": float(tm.mean()),
                     "mean": learned[lm].mean(0).tolist() if lm.any() else None,
                     "true_mean": true_hidden[tm].mean(0).tolist() if tm.any() else None}
    return out


def own_modes(scenario) -> np.ndarray:
    """Each human's own mode of each joint mode: ``(modes, humans)`` names, from the joint mode
    names ``"a/b/c"`` (one column for plain names)."""
    parts = [m.split("/") for m in scenario.mode_names]
    if len({len(p) for p in parts}) != 1:
        raise ValueError(f"joint mode names of unequal parts: {scenario.mode_names}")
    return np.array(parts)


def humans_of(scenario) -> int:
    """The number of humans whose own modes the joint mode names list (1: plain names)."""
    return own_modes(scenario).shape[1]


def human_dim(scenario) -> int:
    """The hidden parameters of each human: its equal, contiguous slice of the hidden vector."""
    humans = humans_of(scenario)
    if scenario.hidden_dim % humans:
        raise ValueError(f"{scenario.hidden_dim} hidden parameters do not split into {humans} humans' equal slices")
    return scenario.hidden_dim // humans


def per_human_summary(belief: Belief, scenario, n: int = 20000, seed: int = 0) -> list[dict]:
    """Per human: ``{"human": k, mode: {weight, true_weight, mean, true_mean, max_abs_mean_error,
    std, true_std}}`` for each of its own modes (module docstring; the same draws as
    ``prior_summary``; ``std``: the spread of that human's parameters within the mode)."""
    learned, modes, true_hidden, true_modes = _draws(belief, scenario, n, seed)
    names, h = own_modes(scenario), human_dim(scenario)
    humans = names.shape[1]
    out = []
    for k in range(humans):
        own = names[:, k]
        lm, tm = own[modes], own[true_modes]
        row: dict = {"human": k}
        for mode in dict.fromkeys(own):
            a, b = lm == mode, tm == mode
            sl = slice(k * h, (k + 1) * h)
            mean = learned[a, sl].mean(0) if a.any() else None
            true_mean = true_hidden[b, sl].mean(0) if b.any() else None
            err = None if mean is None or true_mean is None else float(np.abs(mean - true_mean).max())
            row[mode] = {"weight": float(a.mean()), "true_weight": float(b.mean()),
                         "mean": None if mean is None else mean.tolist(),
                         "true_mean": None if true_mean is None else true_mean.tolist(), "max_abs_mean_error": err,
                         "std": learned[a, sl].std(0).tolist() if a.sum() > 1 else None,
                         "true_std": true_hidden[b, sl].std(0).tolist() if b.sum() > 1 else None}
        out.append(row)
    return out


def largest_errors(rows: list[dict]) -> dict:
    """The largest weight error and mean error over ``per_human_summary``'s cells."""
    cells = [c for r in rows for k, c in r.items() if k != "human"]
    errs = [c["max_abs_mean_error"] for c in cells]
    return {"weight_error": max(abs(c["weight"] - c["true_weight"]) for c in cells),
            "mean_error": None if None in errs else max(errs)}
