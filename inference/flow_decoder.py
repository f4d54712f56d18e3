"""A bijective decoder: a coupling flow of monotone maps from the latent to the pre-activations.

The paper's decoder is an MLP from a 16-dimensional latent to the ``h`` hidden parameters. Its
pushforward of ``N(0, I)`` may be lower-dimensional than the box of hidden parameters (the
intersection VAE's is a curve through the 2-D box: one latent dimension active of 16), so the
learned prior, and every posterior, has no density off that curve. ``CouplingFlow`` maps an
``h``-dimensional latent one to one onto ``R^h`` (then ``StructuredVAE.squash`` maps that onto the
box), so the learned prior has a density on the whole box (the VAE's ``decoder = "flow"``).

Each of its layers keeps one part ``A`` of the coordinates and maps every coordinate of the other
part ``B`` by a strictly increasing function of it whose parameters are given by a network of
``A`` (a coupling layer; Dinh et al., 2017, with a monotone map in place of the affine one)::

    y_b = c + e^s z_b + (1/M) sum_m e^{w_m} tanh(e^{u_m} (z_b - c_m)),     (c, s, w, u, c_m) = net(z_A)

with ``s``, ``w_m``, ``u_m`` bounded to ``[-bound, bound]`` (``bound * tanh(raw / bound)``), so
the slope lies in ``[e^{-bound}, e^{bound} + e^{2 bound}]`` and each layer is a bijection of
``R^h``. The parts alternate between the halves of the coordinates; with ``h = 1`` the part ``A`` is empty and
the parameters are learned constants. ``M`` tanh terms make a one-dimensional map steep in some places and flat in
others, which is how ``N(0, 1)`` becomes a two-mode prior. ``inverse`` inverts the flow (bisection per
layer); the ELBO never needs it, nor the Jacobian, since its KL is taken in the latent space.
At initialization every layer is ``z + tanh``-terms with zero shift, the same map for every ``z_A``.
"""
from __future__ import annotations

import torch
from torch import nn

from .networks import mlp

Tensor = torch.Tensor


class _MonotoneCoupling(nn.Module):
    """One layer: coordinates ``kept`` pass through, coordinates ``mapped`` get a monotone map
    whose parameters are a network of the kept ones (learned constants when none are kept)."""

    def __init__(self, kept: list[int], mapped: list[int], hidden: tuple[int, ...], terms: int, bound: float):
        super().__init__()
        self.kept, self.mapped, self.terms, self.bound = kept, mapped, terms, bound
        self.n_params = 2 + 3 * terms  # shift, log-slope, then per term: log-weight, log-rate, centre
        init = torch.zeros(len(mapped), self.n_params)
        init[:, 2 + 2 * terms:] = torch.linspace(-1.5, 1.5, terms)  # the terms' centres spread over N(0, 1)
        if kept:
            self.net = mlp([len(kept), *hidden, len(mapped) * self.n_params])
            last = self.net[-1]
            nn.init.zeros_(last.weight)  # every z_A starts with the same map
            with torch.no_grad():
                last.bias.copy_(init.flatten())
        else:
            self.constants = nn.Parameter(init.flatten())

    def _parameters_of(self, z: Tensor) -> tuple[Tensor, ...]:
        if self.kept:
            raw = self.net(z[:, self.kept])
        else:
            raw = self.constants.to(z).expand(z.shape[0], -1)
        raw = raw.view(z.shape[0], len(self.mapped), self.n_params)
        M, b = self.terms, self.bound
        limit = lambda t: b * torch.tanh(t / b)  # noqa: E731
        shift, log_slope = raw[..., 0], limit(raw[..., 1])
        log_w, log_u, centre = limit(raw[..., 2:2 + M]), limit(raw[..., 2 + M:2 + 2 * M]), raw[..., 2 + 2 * M:]
        return shift, log_slope, log_w, log_u, centre

    @staticmethod
    def _map(x: Tensor, shift, log_slope, log_w, log_u, centre) -> Tensor:
        """The monotone map of ``x (N, |B|)`` (its parameters per element)."""
        bumps = (log_w.exp() * torch.tanh(log_u.exp() * (x[..., None] - centre))).mean(-1)
        return shift + log_slope.exp() * x + bumps

    def forward(self, z: Tensor) -> Tensor:
        out = z.clone()
        out[:, self.mapped] = self._map(z[:, self.mapped], *self._parameters_of(z))
        return out

    def inverse(self, y: Tensor, iterations: int = 100) -> Tensor:
        """The ``z`` with ``forward(z) = y`` (``y (N, h)``), by bisection on each mapped coordinate."""
        p = self._parameters_of(y)  # the kept coordinates are the same in z and y
        target = y[:, self.mapped]
        shift, log_slope, log_w = p[0], p[1], p[2]
        # |map(x) - shift - e^s x| <= max_m e^{w_m}, so the root lies within this bracket
        reach = (target - shift).abs() + log_w.exp().amax(-1)
        lo, hi = -reach / log_slope.exp(), reach / log_slope.exp()
        for _ in range(iterations):
            mid = (lo + hi) / 2
            above = self._map(mid, *p) > target
            hi, lo = torch.where(above, mid, hi), torch.where(above, lo, mid)
        out = y.clone()
        out[:, self.mapped] = (lo + hi) / 2
        return out


class CouplingFlow(nn.Module):
    """A bijection of ``R^dim`` (see the module docstring): ``layers`` monotone coupling layers,
    their networks of sizes ``hidden``, ``terms`` tanh terms per map, log-slopes bounded by ``bound``."""

    def __init__(self, dim: int, layers: int = 4, hidden: tuple[int, ...] = (80, 80), terms: int = 4, bound: float = 2.0):
        super().__init__()
        if not isinstance(dim, int) or dim < 1:
            raise ValueError(f"dim must be an integer >= 1, got {dim!r}")
        if not isinstance(layers, int) or layers < 1:
            raise ValueError(f"layers must be an integer >= 1, got {layers!r}")
        if not isinstance(terms, int) or terms < 1:
            raise ValueError(f"terms must be an integer >= 1, got {terms!r}")
        if not bound > 0:
            raise ValueError(f"bound must be > 0, got {bound!r}")
        self.dim = dim
        half = list(range(dim // 2)), list(range(dim // 2, dim))
        parts = [([], [0])] * layers if dim == 1 else [(half[i % 2], half[1 - i % 2]) for i in range(layers)]
        self.layers = nn.ModuleList(_MonotoneCoupling(kept, mapped, tuple(hidden), terms, bound) for kept, mapped in parts)

    def _check(self, x: Tensor) -> Tensor:
        if x.shape[-1:] != (self.dim,):
            raise ValueError(f"expected (..., {self.dim}), got {tuple(x.shape)}")
        return x.reshape(-1, self.dim)

    def forward(self, z: Tensor) -> Tensor:
        """Pre-activations ``(..., dim)`` of latents ``(..., dim)``."""
        y = self._check(z)
        for layer in self.layers:
            y = layer(y)
        return y.view(z.shape)

    def inverse(self, a: Tensor, iterations: int = 100) -> Tensor:
        """The latents whose image is ``a (..., dim)`` (no gradient; bisection, ``iterations`` per layer)."""
        with torch.no_grad():
            z = self._check(a)
            for layer in reversed(self.layers):
                z = layer.inverse(z, iterations)
        return z.view(a.shape)
