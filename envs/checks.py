"""Checks of what callers pass the simulation and its shells (controls, reset options, episode
masks and indices, mode labels): a real array of the expected shape, or a ``ValueError`` that
says what was expected and what came."""
from __future__ import annotations

import numpy as np
import torch

Tensor = torch.Tensor


def as_real_array(v, name: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """``v`` (array-like or tensor of integers or floats) as a float64 array.

    ``ValueError`` for anything else (bool, complex, strings, objects): a real float array (of
    ``shape``, where given) was expected. Shape and finiteness are the caller's to check.
    """
    want = "a real float array" + ("" if shape is None else f" of shape {shape}")
    if isinstance(v, torch.Tensor):
        if v.dtype == torch.bool or v.is_complex():
            raise ValueError(f"{name} must be {want}, got a tensor of dtype {v.dtype}")
        return v.detach().cpu().to(torch.float64).numpy()
    try:
        arr = np.asarray(v)
    except (TypeError, ValueError) as e:  # ragged nesting and the like
        raise ValueError(f"{name} must be {want}, got {type(v).__name__} ({e})") from None
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be {want}, got dtype {arr.dtype} ({type(v).__name__})")
    return arr.astype(np.float64, copy=False)


def _checked(v, shape: tuple[int, ...], name: str):
    """``v`` as a float array of ``shape``; ``ValueError`` saying what was expected otherwise."""
    arr = as_real_array(v, name, shape)
    if arr.shape != shape:
        if arr.size == int(np.prod(shape)) and arr.ndim <= 1 and shape[0] == 1:
            arr = arr.reshape(shape)
        else:
            raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _checked_mask(mask, B: int, device) -> Tensor:
    m = torch.as_tensor(mask.cpu().numpy() if isinstance(mask, torch.Tensor) else np.asarray(mask), device=device)
    if m.dtype != torch.bool or m.shape != (B,):
        raise ValueError(f"active must be a boolean mask of shape ({B},), got {m.dtype} of shape {tuple(m.shape)}")
    return m


def _episode_indices(episodes, B: int) -> np.ndarray:
    """Episode indices of ``episodes``: integer indices in ``0..B-1`` or a boolean mask ``(B,)``."""
    e = episodes.cpu().numpy() if isinstance(episodes, torch.Tensor) else np.asarray(episodes)
    if e.dtype == bool:
        if e.shape != (B,):
            raise ValueError(f"an episode mask must have shape ({B},), got {e.shape}")
        return np.flatnonzero(e)
    if e.ndim != 1 or (e.size and (not np.issubdtype(e.dtype, np.integer) or e.min() < 0 or e.max() >= B)):
        raise ValueError(f"episodes must be indices in 0..{B - 1} or a boolean mask of {B}, got {episodes!r}")
    if len(np.unique(e)) != len(e):
        raise ValueError(f"episodes are given twice: {episodes!r}")
    return e.astype(np.int64)


def _checked_modes(v, batch: int, mode_names: tuple[str, ...]) -> np.ndarray:
    """Mode labels ``(batch,)`` as int64; ``ValueError`` naming the valid labels otherwise."""
    k = len(mode_names)
    valid = f"integers in 0..{k - 1} ({', '.join(f'{i}: {n}' for i, n in enumerate(mode_names))})"
    arr = v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"modes must be {valid}, got dtype {arr.dtype}")
    if arr.shape != (batch,):
        if batch == 1 and arr.size == 1:
            arr = arr.reshape(1)
        else:
            raise ValueError(f"modes must have shape ({batch},) (one label per episode), got {arr.shape}")
    bad = (arr < 0) | (arr >= k)
    if bad.any():
        raise ValueError(f"modes must be {valid}, got {arr[bad].tolist()}")
    return arr.astype(np.int64)
