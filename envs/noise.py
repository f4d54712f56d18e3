"""Observation noise: what an observer senses of the other players' observed components.

``observation_noise`` is a standard deviation per observed feature (``scenario.observed``, in
the scenario's units: m, m/s, rad), or one number for all of them; 0 (the default) observes
exactly. Each episode draws its noise from a stream of its own, once per time step and per
observed feature, ``N(0, std**2)``, independent across steps, features and episodes. A draw is
reused wherever its component appears (the window's features, ``state`` and ``before``), so
the parts of one observation agree. An observer's own components stay exact (the robot knows
its own state), and so do the state components that are not observed features (for example
the intersection human's speed, which the robot's ``state`` carries as the joint state the
paper's planners take as known). The simulation, the humans' game solves, rewards, contact
and every recorded metric use the true states; only observations are noisy.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

#: observation bounds are widened by this many standard deviations on noisy entries, and the
#: noisy values clipped to them (a Gaussian draw exceeds 4 sigma with probability 6e-5)
NOISE_BOUND_SIGMAS = 4.0


def noise_std(scenario, noise) -> np.ndarray:
    """``noise`` (a number or one per observed feature) as a ``(F,)`` float64 array; ``ValueError``
    saying what was expected otherwise."""
    names = [c.name for c in scenario.observed]
    want = f"a number or {len(names)} numbers (one per observed feature {names})"
    if noise is None:
        return np.zeros(len(names))
    if isinstance(noise, bool) or isinstance(noise, str):
        raise ValueError(f"observation_noise must be {want}, got {noise!r}")
    try:
        arr = np.asarray(noise, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"observation_noise must be {want}, got {noise!r}") from None
    if arr.ndim == 0:
        arr = np.full(len(names), float(arr))
    if arr.shape != (len(names),):
        raise ValueError(f"observation_noise must be {want}, got shape {arr.shape}")
    if not np.isfinite(arr).all() or (arr < 0).any():
        raise ValueError(f"observation_noise must be finite and >= 0, got {arr.tolist()}")
    return arr


def streams(rng, n: int) -> list[np.random.Generator]:
    """One noise stream per episode, spawned from ``rng`` (``Generator.spawn``: child streams of
    its seed sequence, which leave its own draws, the episodes' states and parameters, as they
    are): a numpy ``Generator`` (the batch's, ``n`` children) or ``n`` of them (one child each,
    so an episode's noise depends on its own generator alone)."""
    if isinstance(rng, np.random.Generator):
        return rng.spawn(n)
    rngs = list(rng)
    if len(rngs) != n:
        raise ValueError(f"{n} episodes need {n} generators for their noise, got {len(rngs)}")
    return [g.spawn(1)[0] for g in rngs]


def draw(generators: Sequence[np.random.Generator], steps: int, std: np.ndarray) -> np.ndarray:
    """Noise ``(E, steps, F)`` of episodes, one stream each, scaled by ``std (F,)``."""
    return np.stack([g.standard_normal((steps, len(std))) * std for g in generators])


def state_entries(scenario, observer: int | None) -> tuple[list[int], list[int]]:
    """``(features, state indices)``: the observed features of players other than ``observer``
    (``None``: every observed feature) and their entries in the joint state."""
    xoff = scenario.game.structure.xoff
    feats = [f for f, c in enumerate(scenario.observed) if c.player != observer]
    return feats, [xoff[scenario.observed[f].player] + scenario.observed[f].component for f in feats]


def add_noise(scenario, states, noise, observer: int | None):
    """``states (..., n)`` with ``noise (..., F)`` added to the observed components of players
    other than ``observer`` (numpy or torch, like ``states``)."""
    feats, idx = state_entries(scenario, observer)
    out = states.clone() if isinstance(states, torch.Tensor) else np.array(states, dtype=np.float64)
    if idx:
        out[..., idx] = out[..., idx] + noise[..., feats]
    return out
