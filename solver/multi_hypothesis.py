"""The multi-hypothesis (contingency) game used to plan against a belief.

From a base game with players ``0..N-1``, an *ego* player (the robot) and ``K`` weighted
hypotheses ``theta_k`` (``w_k >= 0``, ``sum w_k = 1``), the multi-hypothesis game has

- ``K`` copies of every body, copy ``k`` living in hypothesis ``k``;
- one ego player who owns its ``K`` copies, applies one shared plan over the first
  ``branching_time`` stages (the copies share those controls) and one branch per hypothesis
  after it, and minimizes the belief-weighted sum ``sum_k w_k J_ego(copy k; theta_k)``;
- one player per (hypothesis, other player), with that player's cost under ``theta_k``,
  reacting to the ego's copy ``k``: each hypothesis has its own human.

``branching_time = T`` shares the whole plan: planning in expectation (B-PinE). A smaller
branching time gives a contingency plan (the first control is always shared: it is the one
executed). The parameter vector is ``(theta_1, ..., theta_K, w_1, ..., w_K)``; build it with
``pack_parameters``. Weights are clamped below at ``weight_floor`` and renormalized, because a
branch with zero weight has no cost and hence no well-defined plan.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from .game import Body, Player, SharedControls, TrajectoryGame
from .parameters import ParameterBlock, ParameterLayout
from .terms import Remap

Tensor = torch.Tensor


@dataclass(frozen=True)
class MultiHypothesisGame:
    """A multi-hypothesis game with the maps back to its base game."""

    game: TrajectoryGame
    base: TrajectoryGame
    ego: int
    num_hypotheses: int
    branching_time: int
    weight_floor: float = 1e-3

    def body(self, hypothesis: int, base_body: int) -> int:
        return hypothesis * len(self.base.bodies) + base_body

    def pack_parameters(self, thetas: Tensor, weights: Tensor) -> Tensor:
        """``(B, K, p)`` hypotheses and ``(B, K)`` weights -> ``(B, K p + K)``."""
        K, p = self.num_hypotheses, self.base.param_dim
        if thetas.ndim != 3 or thetas.shape[1:] != (K, p):
            raise ValueError(f"thetas must have shape (B, {K}, {p}), got {tuple(thetas.shape)}")
        if weights.shape != thetas.shape[:2]:
            raise ValueError(f"weights must have shape (B, {K}), got {tuple(weights.shape)}")
        if (weights < 0).any() or not torch.isfinite(weights).all():
            raise ValueError("belief weights must be finite and non-negative")
        w = weights.to(thetas.dtype).clamp(min=self.weight_floor)
        w = w / w.sum(-1, keepdim=True)
        return torch.cat((thetas.reshape(thetas.shape[0], K * p), w), -1)

    def initial_states(self, x0: Tensor) -> Tensor:
        """Base-game joint states ``(B, n)`` -> the same state in every hypothesis ``(B, K n)``."""
        if x0.ndim != 2 or x0.shape[1] != self.base.state_dim:
            raise ValueError(f"x0 must have shape (B, {self.base.state_dim}), got {tuple(x0.shape)}")
        return x0.repeat(1, self.num_hypotheses)

    def hypothesis_states(self, states: Tensor) -> Tensor:
        """Joint states ``(B, T+1, K n)`` of a solution -> ``(B, K, T+1, n)`` per hypothesis."""
        B, T1, _ = states.shape
        return states.view(B, T1, self.num_hypotheses, -1).transpose(1, 2)

    def hypothesis_controls(self, controls: Tensor) -> Tensor:
        B, T, _ = controls.shape
        return controls.view(B, T, self.num_hypotheses, -1).transpose(1, 2)

    def ego_controls(self, controls: Tensor) -> Tensor:
        """The ego's plan in hypothesis 0 ``(B, T, m_ego)``; its first ``branching_time``
        controls are the ones shared by all hypotheses."""
        st = self.base.structure
        o = st.uoff
        return self.hypothesis_controls(controls)[:, 0, :, o[self.ego] : o[self.ego + 1]]


def multi_hypothesis_game(
    base: TrajectoryGame, ego: int, num_hypotheses: int, branching_time: int | None = None,
    weight_floor: float = 1e-3,
) -> MultiHypothesisGame:
    """Build the ``num_hypotheses``-hypothesis game of ``base`` for the ego player ``ego``."""
    K, T = num_hypotheses, base.horizon
    tb = T if branching_time is None else branching_time
    if K < 1:
        raise ValueError(f"num_hypotheses must be >= 1, got {K}")
    if not 1 <= tb <= T:
        raise ValueError(f"branching_time must be in [1, {T}], got {tb}")
    if not 0 <= ego < len(base.players):
        raise ValueError(f"ego must be a player index in [0, {len(base.players)}), got {ego}")
    if base.shared_controls:
        raise ValueError("the base game of a multi-hypothesis game cannot have shared controls")
    for pl in base.players:
        if any(t.scale is not None for t in pl.costs):
            raise ValueError("the base game's cost terms must not be scaled by theta entries")
    nb, p = len(base.bodies), base.param_dim

    def remap(k: int) -> Remap:
        return Remap({b: k * nb + b for b in range(nb)}, lambda i, k=k: k * p + i)

    bodies = []
    for k in range(K):
        r = remap(k)
        for b in base.bodies:
            bodies.append(Body(f"{b.name}[{k}]", b.dynamics, tuple(t.remap(r) for t in b.constraints)))
    ego_pl = base.players[ego]
    ego_costs = []
    for k in range(K):
        r = remap(k)
        ego_costs += [_scaled(t.remap(r), K * p + k) for t in ego_pl.costs]
    players = [Player(ego_pl.name, tuple(k * nb + b for k in range(K) for b in ego_pl.bodies), tuple(ego_costs))]
    for k in range(K):
        r = remap(k)
        for i, pl in enumerate(base.players):
            if i != ego:
                players.append(Player(f"{pl.name}[{k}]", tuple(k * nb + b for b in pl.bodies),
                                      tuple(t.remap(r) for t in pl.costs)))
    shared_constraints = tuple(t.remap(remap(k)) for k in range(K) for t in base.shared_constraints)
    shared_controls = tuple(
        SharedControls(k * nb + b, b, tb) for k in range(1, K) for b in ego_pl.bodies
    )
    blocks = tuple(
        ParameterBlock(f"h{k}.{blk.name}", blk.size, blk.player) for k in range(K) for blk in base.parameters.blocks
    ) + (ParameterBlock("belief_weights", K),)
    game = TrajectoryGame(T, tuple(bodies), tuple(players), ParameterLayout(blocks), shared_constraints, shared_controls)
    return MultiHypothesisGame(game, base, ego, K, tb, weight_floor)


def _scaled(term, index: int):
    return dataclasses.replace(term, scale=index)
