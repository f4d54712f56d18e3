"""Whether a model's observation model explains a window at the true parameters.

A posterior can be wrong for two reasons the report should tell apart: the encoder maps the
window to the wrong place (amortization), or the observation model itself does not explain the
window at the truth, so that even the exact posterior sits elsewhere. The second is measured by
one prediction per window at the true hidden parameters: the squared residuals of the model's
normalized features, in units of its likelihood variance,

    m(y) = ||normalize(predict(theta_true)) - normalize(y)||^2 / s^2,

which for a window drawn from the observation model at the truth is chi-square distributed with
``W F`` degrees of freedom (``W`` steps, ``F`` features). A window whose ``m`` exceeds that
distribution's ``level`` quantile (``misfit_threshold``) is one the model misfits at the truth;
a failed prediction counts as a misfit (``m = inf``). The data's windows are nearly noiseless,
so most have ``m`` near 0 under a closed-loop model and a misfit is a window the prediction does
not reproduce. On the 4-player intersection that is the rollout's cold start: replayed warm from
its episode's start, as the data were made, every misfitted window of the report's 300 is
reproduced (``m < 1e-15``), while the rollout that starts cold at the window finds another
equilibrium (``research/warm_replay_misfits.py``; ``docs/inference.md``, "The observation model's
misfit at the truth").
"""
from __future__ import annotations

import math

import torch

from ..refinement import residuals

Tensor = torch.Tensor
MISFIT_LEVEL = 0.999  #: the chi-square quantile above which a window counts as misfitted at the truth


def misfit_at_truth(model, truth: Tensor, windows: Tensor, before: Tensor, theta_known: Tensor,
                    batch: int = 4096, solver_options=None) -> Tensor:
    """``m`` of each window ``(B,)`` (module docstring) at its true hidden parameters ``truth (B,
    h)``, from the states ``before (B, n)`` with known parameters ``theta_known (B, p)``: one
    prediction of ``model``'s observation model each (in calls of ``batch``, with
    ``solver_options``); ``inf`` where it failed."""
    truth = torch.as_tensor(truth, dtype=torch.float64)
    if truth.ndim != 2 or truth.shape[0] != windows.shape[0]:
        raise ValueError(f"truth must be (B, h) with one row per window ({windows.shape[0]}), got {tuple(truth.shape)}")
    err, ok = residuals(model, truth[:, None], windows, before, theta_known, batch, solver_options)
    if model.config.feature_variances:
        m = (err[:, 0] ** 2 / model.variances.to(err)).sum((-1, -2))
    else:
        m = (err[:, 0] ** 2).sum((-1, -2)) / model.config.likelihood_variance
    return torch.where(ok[:, 0] & torch.isfinite(m), m, torch.full_like(m, math.inf))


def misfit_threshold(entries: int, level: float = MISFIT_LEVEL) -> float:
    """The ``level`` quantile of the chi-square distribution with ``entries`` degrees of freedom
    (Wilson and Hilferty's cube-root normal approximation at ``level = 0.999``: 3 % above the
    exact quantile at 1 degree of freedom, 0.3 % at 20, 0.02 % at 150)."""
    if not (isinstance(entries, int) and entries >= 1):
        raise ValueError(f"entries must be a positive integer, got {entries!r}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    z = math.sqrt(2) * torch.erfinv(torch.tensor(2 * level - 1, dtype=torch.float64)).item()
    c = 2 / (9 * entries)
    return entries * (1 - c + z * math.sqrt(c)) ** 3
