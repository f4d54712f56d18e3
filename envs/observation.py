"""The flat observation vector of the robot environments, and its documented layout.

``[ state (n) | window (W * F) | before (n) | valid (1) ]`` as float32, where

- ``state``: the current joint state ``x_t`` of all players (what game-theoretic planning
  starts from; the hidden parameters are what the robot does not know);
- ``window``: the fixed-lag buffer of observed features of ``x_{t-W+1} .. x_t``, oldest first,
  row-major ``(W, F)``; features are the scenario's ``observed`` components (the window that
  inference uses), front-padded with those of ``x_0`` early in the episode;
- ``before``: the joint state just before the window, ``x_{t-W}`` (``x_0`` early on): the
  initial state of the game that explains the window (MLE inverse games need it);
- ``valid``: ``min(t, W)``, the number of observed transitions; the window is complete at ``W``.

``ObservationLayout.split`` returns the parts with their shapes restored.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .scenarios.base import Scenario


@dataclass(frozen=True)
class ObservationLayout:
    state_dim: int
    window: int
    feature_dim: int
    feature_names: tuple[str, ...]

    @staticmethod
    def of(scenario: Scenario) -> ObservationLayout:
        return ObservationLayout(scenario.state_dim, scenario.window, scenario.feature_dim,
                                 tuple(c.name for c in scenario.observed))

    @property
    def dim(self) -> int:
        return 2 * self.state_dim + self.window * self.feature_dim + 1

    @property
    def slices(self) -> dict[str, slice]:
        n, wf = self.state_dim, self.window * self.feature_dim
        return {"state": slice(0, n), "window": slice(n, n + wf), "before": slice(n + wf, 2 * n + wf),
                "valid": slice(2 * n + wf, 2 * n + wf + 1)}

    def build(self, state: torch.Tensor, window: torch.Tensor, before: torch.Tensor, valid: torch.Tensor) -> np.ndarray:
        """``(B, dim)`` float32 observations from the simulation's current state and window."""
        B = state.shape[0]
        parts = (state, window.reshape(B, -1), before, valid.reshape(B, 1).to(state.dtype))
        return torch.cat(parts, -1).cpu().numpy().astype(np.float32)

    def split(self, obs) -> dict:
        """The parts of observations ``(..., dim)``: ``state (..., n)``, ``window (..., W, F)``,
        ``before (..., n)``, ``valid (...,)``."""
        if obs.shape[-1] != self.dim:
            raise ValueError(f"observations must have {self.dim} entries in the last axis, got shape {tuple(obs.shape)}")
        s = self.slices
        lead = obs.shape[:-1]
        return {
            "state": obs[..., s["state"]],
            "window": obs[..., s["window"]].reshape(*lead, self.window, self.feature_dim),
            "before": obs[..., s["before"]],
            "valid": obs[..., s["valid"]][..., 0],
        }
