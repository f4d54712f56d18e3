"""A mixture prior that factors over blocks of coordinates: each player's hidden parameters.

Where the players' hidden parameters are drawn independently (the 4-player intersection: each
human's goal from its own two-mode prior, the three modes independent), the joint prior is a
product over players of per-player mixtures. A ``K``-component joint mixture learns the
``C^B`` combinations of ``B`` players' ``C`` modes as ``K = C^B`` free components, each from the
few episodes of its combination (about 15 of 120 for the 4-player scenario's 8), and EM can leave
one dead and another straddling two modes. Tied, the same joint mixture has component ``k`` made
of player ``b``'s mode ``codes[k, b]``: its weight the product of the modes' weights, its mean
and std in player ``b``'s coordinates that mode's. Each player's mode is then learned from all
the episodes in which that player is in it (about 60 of 120).

EM under the ties (``prior_em.em_fit`` with ``factors``) keeps the E-step over the ``K`` joint
components and pools the M-step per player and mode: the responsibilities of every joint
component with player ``b`` in mode ``m`` are summed, and that mode's weight, mean and variance
in ``b``'s coordinates come from them. It is exact EM for the tied family (each block's
parameters appear only in its own factor), so the marginal-likelihood estimate never
decreases. ``tie_mixture`` makes a tied start from any joint mixture (another fit, k-means): per
player, the components' means in its coordinates clustered into ``C`` groups.

The result is an ordinary ``K``-component mixture (``set_latent_prior``), so proposals, the
model file and everything downstream are unchanged.
"""
from __future__ import annotations

import itertools
from typing import NamedTuple

import torch

Tensor = torch.Tensor


class Factors(NamedTuple):
    """Blocks of latent coordinates (disjoint, covering all ``h``) and ``codes (K, B)``: joint
    component ``k``'s mode in block ``b``, each of ``C = per_block`` modes."""
    blocks: tuple[tuple[int, ...], ...]
    codes: Tensor
    per_block: int


def product_factors(blocks, per_block: int, h: int) -> Factors:
    """The ``per_block ** len(blocks)`` combinations of the blocks' modes, in mixed-radix order
    (the last block's mode changes fastest). ``blocks`` must partition ``range(h)``."""
    blocks = tuple(tuple(int(i) for i in b) for b in blocks)
    flat = sorted(i for b in blocks for i in b)
    if not blocks or flat != list(range(h)):
        raise ValueError(f"blocks must partition the latent's {h} coordinates, got {blocks}")
    if isinstance(per_block, bool) or not (int(per_block) == per_block and per_block >= 1):
        raise ValueError(f"per_block must be an integer >= 1, got {per_block!r}")
    per_block = int(per_block)
    codes = torch.tensor(list(itertools.product(range(per_block), repeat=len(blocks))), dtype=torch.long)
    return Factors(blocks, codes.view(-1, len(blocks)), per_block)


def player_factors(blocks, components: int, h: int) -> Factors:
    """``product_factors`` with ``C`` modes per block such that ``C ** len(blocks) == components``
    (the joint mixture's size), or a ``ValueError`` saying there is none."""
    B = len(blocks)
    C = round(components ** (1 / B)) if B else 0
    if B == 0 or C**B != components:
        raise ValueError(f"a prior factored over {B} players needs C^{B} components; {components} is no such power")
    return product_factors(blocks, C, h)


def compose(factors: Factors, log_w: Tensor, mean: Tensor, var: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The joint mixture ``(log weights (K,), means (K, h), variances (K, h))`` of per-block
    modes: ``log_w (B, C)``, ``mean`` and ``var`` lists over blocks of ``(C, |b|)``."""
    K, h = len(factors.codes), sum(len(b) for b in factors.blocks)
    jl = torch.zeros(K, dtype=log_w.dtype)
    jm = torch.empty(K, h, dtype=log_w.dtype)
    jv = torch.empty(K, h, dtype=log_w.dtype)
    for b, coords in enumerate(factors.blocks):
        c = factors.codes[:, b]
        idx = list(coords)
        jl = jl + log_w[b, c]
        jm[:, idx] = mean[b][c]
        jv[:, idx] = var[b][c]
    return jl, jm, jv


def factored_m_step(factors: Factors, g: Tensor, cand: Tensor, std_floor: float) -> tuple[Tensor, Tensor, Tensor]:
    """EM's M-step under the ties (module docstring) from the responsibilities ``g (N, S, K)``
    of candidates ``cand (N, S, h)``: the joint ``(log weights, means, stds)``."""
    C = factors.per_block
    log_w = torch.empty(len(factors.blocks), C, dtype=cand.dtype)
    means, variances = [], []
    for b, coords in enumerate(factors.blocks):
        onehot = torch.nn.functional.one_hot(factors.codes[:, b], C).to(g.dtype)  # (K, C)
        gb = g @ onehot  # (N, S, C): responsibility of block b's mode c
        nb = gb.sum((0, 1)).clamp(min=1e-12)
        log_w[b] = torch.log(nb / nb.sum())
        x = cand[..., list(coords)]
        m = torch.einsum("nsc,nsh->ch", gb, x) / nb[:, None]
        means.append(m)
        variances.append(torch.einsum("nsc,nsch->ch", gb, (x[:, :, None] - m) ** 2) / nb[:, None])
    lw, mean, var = compose(factors, log_w, means, variances)
    return lw, mean, var.sqrt().clamp(min=std_floor)


def _weighted_kmeans(points: Tensor, weights: Tensor, C: int, iterations: int = 50) -> Tensor:
    """Labels ``(K,)`` of weighted k-means of ``points (K, d)`` into ``C`` non-empty groups
    (``K >= C``), deterministic: seeds from the heaviest point, each next one the point of the
    largest weighted squared distance to the seeds so far; then Lloyd's iterations. A group left
    empty (fewer than ``C`` distinct points, or an iteration that empties one) takes the point of
    a larger group farthest from that group's centre, so every group has a point."""
    K = len(points)
    seeds = [int(weights.argmax())]
    for _ in range(1, C):
        score = torch.cdist(points, points[seeds]).amin(-1) ** 2 * weights.clamp(min=1e-12)
        score[seeds] = -1.0  # a point is one group's seed only, even among equal points
        seeds.append(int(score.argmax()))
    centres = points[seeds].clone()
    labels = torch.cdist(points, centres).argmin(-1)
    labels[seeds] = torch.arange(C)
    for _ in range(iterations):
        for c in range(C):
            if not (labels == c).any():  # refill from the larger groups' farthest point
                counts = torch.bincount(labels, minlength=C)
                far = torch.where(counts[labels] > 1, (points - centres[labels]).norm(dim=-1), torch.full((K,), -1.0, dtype=points.dtype))
                labels[int(far.argmax())] = c
        for c in range(C):
            w = weights[labels == c].clamp(min=1e-12)
            centres[c] = (w[:, None] * points[labels == c]).sum(0) / w.sum()
        new = torch.cdist(points, centres).argmin(-1)
        if torch.equal(new, labels) or torch.bincount(new, minlength=C).min() == 0:
            break
        labels = new
    return labels


def tie_mixture(factors: Factors, fit: tuple[Tensor, Tensor, Tensor], std_floor: float = 1e-3) -> tuple[Tensor, Tensor, Tensor]:
    """A tied start from any joint mixture ``fit = (log weights (K,), means, stds (K, h))``: per
    block, the components' means in its coordinates clustered into ``C`` groups (weighted by the
    components' weights); each group a mode with their total weight, their weighted mean, and
    the std of their moment-matched mixture. A tied mixture comes back as itself, up to the
    order of its components."""
    lw, m, s = (torch.as_tensor(t, dtype=torch.float64) for t in fit)
    C = factors.per_block
    if len(m) < C:
        raise ValueError(f"a mixture of {len(m)} components cannot start {C} modes per block")
    w = torch.softmax(lw, 0)
    log_w = torch.empty(len(factors.blocks), C, dtype=torch.float64)
    means, variances = [], []
    for b, coords in enumerate(factors.blocks):
        idx = list(coords)
        labels = _weighted_kmeans(m[:, idx], w, C)
        mb, vb = torch.empty(C, len(idx), dtype=torch.float64), torch.empty(C, len(idx), dtype=torch.float64)
        wb = torch.empty(C, dtype=torch.float64)
        for c in range(C):
            inside = labels == c
            wc = w[inside].clamp(min=1e-12)
            wb[c] = wc.sum()
            mb[c] = (wc[:, None] * m[inside][:, idx]).sum(0) / wc.sum()
            vb[c] = (wc[:, None] * (s[inside][:, idx] ** 2 + (m[inside][:, idx] - mb[c]) ** 2)).sum(0) / wc.sum()
        log_w[b] = torch.log(wb / wb.sum())
        means.append(mb)
        variances.append(vb)
    jl, jm, jv = compose(factors, log_w, means, variances)
    return jl, jm, jv.sqrt().clamp(min=std_floor)


def is_tied(factors: Factors, fit: tuple[Tensor, Tensor, Tensor], atol: float = 1e-9) -> bool:
    """Whether the joint mixture ``fit`` has the ties: per block, components of one mode share
    their mean and std there, and the weights are the products of the modes' weights."""
    lw, m, s = (torch.as_tensor(t, dtype=torch.float64) for t in fit)
    w = torch.softmax(lw, 0)
    prod = torch.ones_like(w)
    for b, coords in enumerate(factors.blocks):
        idx = list(coords)
        for c in range(factors.per_block):
            inside = factors.codes[:, b] == c
            if not (torch.allclose(m[inside][:, idx], m[inside][:1, idx], atol=atol)
                    and torch.allclose(s[inside][:, idx], s[inside][:1, idx], atol=atol)):
                return False
            prod[inside] = prod[inside] * w[inside].sum()
    return bool(torch.allclose(w, prod, atol=atol))
