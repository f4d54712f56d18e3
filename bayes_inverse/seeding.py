"""Seeding for every layer: per-episode seeds and random streams, one ``torch.Generator`` per row of a batch.

A batch is many independent problems, and that includes their randomness: the posterior
samples, k-means seeds and initial guesses of episode ``i`` must not depend on which other
episodes share its batch or on its position there. ``EpisodeStreams`` holds one generator per
episode, seeded from that episode's own seed, and draws every batched random tensor row by
row from the row's generator (``randn``, ``rand``, ``randint``, ``multinomial`` below). The draws are cheap (a few thousand numbers per row per step)
next to the game solves they feed, so the loop over rows costs little.

Anything that takes a ``generator`` in ``belief.py`` and ``mle.py`` accepts either a plain
``torch.Generator`` (one stream for the whole batch, as before) or an ``EpisodeStreams``.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

Tensor = torch.Tensor


def episode_seed(*keys: int) -> int:
    """A 63-bit seed from integer keys (e.g. ``(run seed, trial)``), by ``numpy.random.SeedSequence``."""
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(2, np.uint64)[0] >> np.uint64(1))


class EpisodeStreams:
    """One random generator per episode of a batch.

    Args:
        seeds: one integer seed per episode.
    """

    def __init__(self, seeds: Sequence[int]):
        seeds = [int(s) for s in np.asarray(seeds, dtype=np.int64).reshape(-1)]
        if not seeds:
            raise ValueError("EpisodeStreams needs at least one seed")
        self.seeds = seeds
        self.generators = [torch.Generator().manual_seed(s) for s in seeds]

    def __len__(self) -> int:
        return len(self.generators)

    def check_batch(self, batch: int) -> None:
        if batch != len(self):
            raise ValueError(f"{len(self)} episode streams for a batch of {batch}")


def randn(generator, batch: int, *shape: int, dtype: torch.dtype = torch.float32) -> Tensor:
    """``(batch, *shape)`` normal draws from a ``torch.Generator``, ``EpisodeStreams`` or ``None``."""
    if isinstance(generator, EpisodeStreams):
        generator.check_batch(batch)
        return torch.stack([torch.randn(*shape, generator=g, dtype=dtype) for g in generator.generators])
    return torch.randn(batch, *shape, generator=generator, dtype=dtype)


def rand(generator, batch: int, *shape: int, dtype: torch.dtype = torch.float32) -> Tensor:
    """``(batch, *shape)`` uniform draws; see ``randn``."""
    if isinstance(generator, EpisodeStreams):
        generator.check_batch(batch)
        return torch.stack([torch.rand(*shape, generator=g, dtype=dtype) for g in generator.generators])
    return torch.rand(batch, *shape, generator=generator, dtype=dtype)


def randint(generator, batch: int, high: int) -> Tensor:
    """``(batch,)`` integers in ``[0, high)``; see ``randn``."""
    if isinstance(generator, EpisodeStreams):
        generator.check_batch(batch)
        return torch.cat([torch.randint(0, high, (1,), generator=g) for g in generator.generators])
    return torch.randint(0, high, (batch,), generator=generator)


def multinomial(generator, p: Tensor, n: int | None = None) -> Tensor:
    """``(B,)`` one draw per row of ``p: (B, S)``, or ``(B, n)`` draws with replacement; see ``randn``."""
    k, rep = (1, False) if n is None else (n, True)
    if isinstance(generator, EpisodeStreams):
        generator.check_batch(p.shape[0])
        out = torch.stack([torch.multinomial(p[i], k, replacement=rep, generator=g) for i, g in enumerate(generator.generators)])
    else:
        out = torch.multinomial(p, k, replacement=rep, generator=generator)
    return out[:, 0] if n is None else out
