"""Whether a window starts, and runs, where the training windows do.

An amortized encoder learns its map from windows to posteriors on the start states it was
trained on (the training windows', or the sleep phase's simulations from them). A held-out
window whose start state leaves that range asks it to extrapolate, and its posterior can be
confidently wrong even where the likelihood is clear. The report groups windows by this check
and names, for its worst windows, which coordinates of the start state left the range.

The check is per coordinate: a coordinate of ``before`` (the joint state just before the
window) below the training windows' minimum or above their maximum (``outside_training_range``),
and an observed feature of the window that goes, at some step, below or above every value the
training windows show (``features_outside_training_range``). It is a coarse test (a
start state can be unusual in a combination of coordinates each inside its range), but it is
cheap, needs no model, and says which coordinate is out.
"""
from __future__ import annotations

import numpy as np


def outside_training_range(train_before: np.ndarray, before: np.ndarray) -> np.ndarray:
    """Per window and coordinate, whether the start state ``before (B, n)`` lies outside the
    range ``[min, max]`` of the training start states ``train_before (N, n)``: ``(B, n)`` bool."""
    train_before, before = np.asarray(train_before, dtype=np.float64), np.asarray(before, dtype=np.float64)
    if train_before.ndim != 2 or len(train_before) == 0:
        raise ValueError(f"train_before must be (N, n) with N >= 1, got shape {train_before.shape}")
    if before.ndim != 2 or before.shape[1] != train_before.shape[1]:
        raise ValueError(f"before must be (B, {train_before.shape[1]}), got shape {before.shape}")
    lo, hi = train_before.min(0), train_before.max(0)
    return (before < lo) | (before > hi)


def features_outside_training_range(train_windows: np.ndarray, windows: np.ndarray) -> np.ndarray:
    """Per window and observed feature, whether the window ``(B, W, F)`` goes at some step
    outside the range of that feature over all steps of the training windows ``(N, W', F)``:
    ``(B, F)`` bool."""
    train_windows, windows = np.asarray(train_windows, dtype=np.float64), np.asarray(windows, dtype=np.float64)
    if train_windows.ndim != 3 or len(train_windows) == 0:
        raise ValueError(f"train_windows must be (N, W, F) with N >= 1, got shape {train_windows.shape}")
    if windows.ndim != 3 or windows.shape[2] != train_windows.shape[2]:
        raise ValueError(f"windows must be (B, W, {train_windows.shape[2]}), got shape {windows.shape}")
    lo, hi = train_windows.min((0, 1)), train_windows.max((0, 1))
    return (windows.min(1) < lo) | (windows.max(1) > hi)
