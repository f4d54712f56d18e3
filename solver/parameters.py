"""Declared layout of a game's parameter vector ``theta``.

A game's costs and constraints read parameters from one flat vector ``theta: (B, p)``. The
layout names contiguous blocks of it (``"goal"`` of player ``"human"``, say), so that scenarios
can say which entries are hidden and inference code can address them by name instead of by
magic index.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class ParameterBlock:
    name: str
    size: int
    player: str | None = None

    @property
    def key(self) -> str:
        return f"{self.player}.{self.name}" if self.player is not None else self.name


@dataclass(frozen=True)
class ParameterLayout:
    """Ordered blocks of ``theta``; ``slice(key)`` gives where block ``key`` lives."""

    blocks: tuple[ParameterBlock, ...] = ()

    def __post_init__(self):
        keys = [b.key for b in self.blocks]
        if len(set(keys)) != len(keys):
            raise ValueError(f"duplicate parameter block names: {keys}")
        for b in self.blocks:
            if b.size < 1:
                raise ValueError(f"parameter block {b.key} must have size >= 1, got {b.size}")

    @staticmethod
    def of(*blocks: tuple) -> ParameterLayout:
        """``ParameterLayout.of(("goal", 2, "robot"), ("goal", 2, "human"))``."""
        return ParameterLayout(tuple(ParameterBlock(*b) for b in blocks))

    @property
    def dim(self) -> int:
        return sum(b.size for b in self.blocks)

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(b.key for b in self.blocks)

    def slice(self, key: str) -> slice:
        start = 0
        for b in self.blocks:
            if b.key == key:
                return slice(start, start + b.size)
            start += b.size
        raise KeyError(f"no parameter block {key!r}; blocks are {self.keys}")

    def indices(self, keys: Iterable[str]) -> tuple[int, ...]:
        out: list[int] = []
        for k in keys:
            s = self.slice(k)
            out.extend(range(s.start, s.stop))
        return tuple(out)

    def pack(self, values: dict[str, torch.Tensor], batch_size: int | None = None) -> torch.Tensor:
        """Build ``theta: (B, p)`` from a dict of per-block tensors ``(B, size)`` or ``(size,)``."""
        missing = set(self.keys) - set(values)
        extra = set(values) - set(self.keys)
        if missing or extra:
            raise ValueError(f"pack needs exactly the blocks {self.keys}; missing {sorted(missing)}, unknown {sorted(extra)}")
        parts = []
        for b in self.blocks:
            v = torch.as_tensor(values[b.key], dtype=torch.float64)
            if v.shape[-1] != b.size:
                raise ValueError(f"block {b.key} expects {b.size} entries, got shape {tuple(v.shape)}")
            parts.append(v)
        B = batch_size or max((p.shape[0] for p in parts if p.ndim == 2), default=1)
        return torch.cat([p.expand(B, -1) if p.ndim == 2 else p.expand(B, p.shape[-1]) for p in parts], -1)

    def unpack(self, theta: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: theta[..., self.slice(k)] for k in self.keys}

    def concat(self, other: ParameterLayout, prefix: str = "") -> ParameterLayout:
        blocks = tuple(ParameterBlock(prefix + b.name, b.size, b.player) for b in other.blocks)
        return ParameterLayout(self.blocks + blocks)


def check_theta(theta: torch.Tensor, layout_dim: int, batch: int | None = None) -> None:
    if not isinstance(theta, torch.Tensor):
        raise ValueError(f"theta must be a torch.Tensor of shape (B, {layout_dim}), got {type(theta).__name__}")
    if theta.ndim != 2 or theta.shape[1] != layout_dim:
        raise ValueError(f"theta must have shape (B, {layout_dim}), got {tuple(theta.shape)}")
    if batch is not None and theta.shape[0] != batch:
        raise ValueError(f"theta has batch size {theta.shape[0]} but the initial states have {batch}")
    if not torch.isfinite(theta).all():
        bad = (~torch.isfinite(theta)).any(-1).nonzero().flatten().tolist()
        raise ValueError(f"theta contains NaN or inf in batch entries {bad[:10]}")
