from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from .noise import NOISE_BOUND_SIGMAS, noise_std, state_entries
from .scenarios.base import Scenario


@dataclass(frozen=True)
class ObservationLayout:
    state_dim: int
    window: int
    feature_dim: int
    feature_names: tuple[str, ...]
    state_names: tuple[str, ...] = ()  #: ``"<player>.<state component>"`` per joint state entry
    known_indices: tuple[int, ...] = ()  #: the parameter entries of ``known``
    known_blocks: tuple[tuple[str, int, int], ...] = ()  #: ``(key, start, stop)`` within ``known``
    player: int | None = None  #: the observer

    @staticmethod
    def of(scenario: Scenario, player: int | None = None) -> ObservationLayout:
        """The layout of ``player``'s observations (default: the robot's)."""
        p = scenario.robot if player is None else player
        names = []
        for i, dyn in enumerate(scenario.game.dynamics.subsystems):
            names += [f"{scenario.player_names[i]}.{c}" for c in dyn.state_names]
        hidden = set(scenario.hidden_indices) if p == scenario.robot else set()
        known, blocks = [], []
        layout = scenario.game.parameters
        for key in layout.keys:
            sl = layout.slice(key)
            idx = [j for j in range(sl.start, sl.stop) if j not in hidden]
            if idx:
                blocks.append((key, len(known), len(known) + len(idx)))
                known += idx
        return ObservationLayout(scenario.state_dim, scenario.window, scenario.feature_dim,
                                 tuple(c.name for c in scenario.observed), tuple(names), tuple(known), tuple(blocks), p)

    @property
    def dim(self) -> int:
        return 2 * self.state_dim + self.window * self.feature_dim + 1 + len(self.known_indices)

    @property
    def slices(self) -> dict[str, slice]:
        n, wf, k = self.state_dim, self.window * self.feature_dim, len(self.known_indices)
        return {"state": slice(0, n), "window": slice(n, n + wf), "before": slice(n + wf, 2 * n + wf),
                "valid": slice(2 * n + wf, 2 * n + wf + 1), "known": slice(2 * n + wf + 1, 2 * n + wf + 1 + k)}

    @property
    def names(self) -> tuple[str, ...]:
        """The name of every entry of the observation vector (``"state/robot.v"``,
        ``"window[3]/human.v"``, ``"before/robot.px"``, ``"valid"``, ``"known/robot.goal[0]"``)."""
        out = [f"state/{c}" for c in self.state_names]
        out += [f"window[{t}]/{f}" for t in range(self.window) for f in self.feature_names]
        out += [f"before/{c}" for c in self.state_names] + ["valid"]
        for key, a, b in self.known_blocks:
            out += [f"known/{key}[{j}]" for j in range(b - a)]
        return tuple(out)

    def bounds(self, scenario: Scenario, observation_noise=None) -> tuple[np.ndarray, np.ndarray]:
        """Finite bounds ``(low (dim,), high (dim,))`` of every entry: the states and the window's
        features within what an episode can reach from a reset's ``x0`` (``scenario.state_box``
        of its ``state_box()``: the road's extent and the speed and turn limits over the episode),
        ``valid`` within ``[0, W]`` and the known parameters within the prior's
        (``scenario.parameter_box``). With ``observation_noise`` (a standard deviation per
        observed feature), the entries the observer senses with noise are widened by
        ``NOISE_BOUND_SIGMAS`` standard deviations on both sides."""
        slo, shi = scenario.state_box(scenario.state_box())
        feat = [scenario.game.structure.xoff[c.player] + c.component for c in scenario.observed]
        widen_state = np.zeros(self.state_dim)
        widen_feat = np.zeros(self.feature_dim)
        std = noise_std(scenario, observation_noise)
        feats, idx = state_entries(scenario, self.player)
        widen_state[idx] = NOISE_BOUND_SIGMAS * std[feats]
        widen_feat[feats] = NOISE_BOUND_SIGMAS * std[feats]
        plo, phi = scenario.parameter_box()
        known = list(self.known_indices)
        flo, fhi = slo[feat] - widen_feat, shi[feat] + widen_feat
        slo, shi = slo - widen_state, shi + widen_state
        lo = np.concatenate([slo, np.tile(flo, self.window), slo, [0.0], plo[known]])
        hi = np.concatenate([shi, np.tile(fhi, self.window), shi, [float(self.window)], phi[known]])
        return lo, hi

    @functools.cached_property
    def _entry_index(self) -> dict[str, int]:
        """``names`` -> position in the observation vector."""
        return {n: i for i, n in enumerate(self.names)}

    def build(self, state: torch.Tensor, window: torch.Tensor, before: torch.Tensor, valid: torch.Tensor,
              theta: torch.Tensor, clip: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """``(B, dim)`` float64 observations from the simulation's current state, window and
        parameters ``theta (B, p)``; ``clip``: bounds ``(low, high)`` the values are clipped to
        (the observation space's, for noisy observations)."""
        B = state.shape[0]
        known = theta[:, list(self.known_indices)].to(state.dtype)
        parts = (state, window.reshape(B, -1).to(state.dtype), before, valid.reshape(B, 1).to(state.dtype), known)
        out = torch.cat(parts, -1).cpu().numpy().astype(np.float64)
        return out if clip is None else np.clip(out, clip[0], clip[1])

    def split(self, obs) -> dict:
        """The parts of observations ``(..., dim)``: ``state (..., n)``, ``window (..., W, F)``,
        ``before (..., n)``, ``valid (...,)``, ``known (..., k)``."""
        if obs.shape[-1] != self.dim:
            raise ValueError(f"observations must have {self.dim} entries in the last axis, got shape {tuple(obs.shape)}")
        s = self.slices
        lead = obs.shape[:-1]
        return {
            "state": obs[..., s["state"]],
            "window": obs[..., s["window"]].reshape(*lead, self.window, self.feature_dim),
            "before": obs[..., s["before"]],
            "valid": obs[..., s["valid"]][..., 0],
            "known": obs[..., s["known"]],
        }

    def get(self, obs, name: str):
        """One named field of observations ``(..., dim)``: a part of ``split``, a component of
        the current state (``"robot.v"``: ``(...,)``), a known parameter block
        (``"robot.goal"``: ``(..., size)``) or any single entry by its name in ``names``
        (``"state/robot.v"``, ``"window[3]/human.v"``, ``"known/robot.goal[0]"``: ``(...,)``)."""
        if name in self.slices:
            return self.split(obs)[name]
        if obs.shape[-1] != self.dim:
            raise ValueError(f"observations must have {self.dim} entries in the last axis, got shape {tuple(obs.shape)}")
        if name in self.state_names:
            return obs[..., self.state_names.index(name)]
        for key, a, b in self.known_blocks:
            if key == name:
                k0 = self.slices["known"].start
                return obs[..., k0 + a : k0 + b]
        entry = self._entry_index.get(name)
        if entry is not None:
            return obs[..., entry]
        raise KeyError(f"no observation field {name!r}; fields: {list(self.slices)}, state components "
                       f"{list(self.state_names)}, known parameters {[k for k, _, _ in self.known_blocks]}, or "
                       f"one entry of names (e.g. {self.names[0]!r})")

    def known_parameters(self, obs, param_dim: int):
        """Full parameter vectors ``(..., p)`` from observations: the known entries in place, the others 0
        (what ``Scenario.known_parameters`` gives; numpy or torch like ``obs``)."""
        known = self.split(obs)["known"]
        if isinstance(known, torch.Tensor):
            out = known.new_zeros(*known.shape[:-1], param_dim)
        else:
            out = np.zeros((*known.shape[:-1], param_dim), dtype=np.asarray(known).dtype)
        out[..., list(self.known_indices)] = known
        return out
