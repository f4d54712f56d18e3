"""Batched simulation core: B episodes of one scenario advanced in lockstep.

Every step, the *internal* players (by default the humans) act by model-predictive game play:
the game is solved with the true parameters from the current joint state, warm-started from
the previous step's solution shifted by one stage, and each internal player applies the first
control of its equilibrium plan. The *external* players (by default the robot) take their
controls from the caller. One batched solve per step serves all internal players of all B
episodes. If the solve of an episode fails (see ``GameSolution.status``) the episode's
``fallbacks`` counter grows, the next solve of that episode starts cold, and its internal
players act by ``human_on_failure``: ``"brake"`` (default) applies the scenario's safe
control (brake toward standstill, no steering); ``"unconverged_plan"`` applies the first
control of the unconverged plan, clipped to the control bounds (the reference's humans
follow their solver's unconverged output), and brakes only where that plan is not finite.
``warm_start_shift`` (1, default; 0: the previous solution as it is, as the reference does)
is how many stages the previous step's solution is advanced to warm-start the next solve.

External controls are validated: a wrong shape, NaN/inf or a dtype that is not a real number
(integers and floats are accepted; bool, complex, strings and objects are not) raises
``ValueError``; values outside the control bounds are clipped to them (and counted in
``clipped``). Reset options are validated the same way; ``modes`` must be integer labels of
the scenario's modes. The joint state follows the
same dynamics the solver uses (``game.dynamics.step``). Rewards are minus each player's stage
cost of the applied controls and the reached state. Episodes end by truncation after
``scenario.episode_steps`` transitions. The core has no terminal states of its own: contact
(``scenario.contact``) is recorded each step (``in_contact``, ``contact_steps``) and an
environment made with ``terminate_on_contact`` ends an episode there.

Each episode has its own time index (``times``): ``reset_episodes`` restarts some episodes
while the others go on (vector environments' autoreset), and every step is still one batched
solve over all B episodes. Episodes started together stay in lockstep, and ``t`` is then
their common time index.

Histories: ``states`` keeps every joint state of the episode ``(B, steps + 1, n)``, which
observation windows and datasets are cut from.

Observation noise (``observation_noise``, a standard deviation per observed feature; default
0): each episode draws its noise for the whole episode at its reset from a stream of its own
(spawned from the episode's generator, whose own draws it leaves as they are), and
``observation(observer)`` gives what an observer senses, the other players' observed components noisy (``noise.py``). The simulation itself,
``states``, ``window()``, the humans' solves, rewards and contact use the true states.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from bayes_inverse.solver import SolverOptions, shift_warm_start, solve, stage_costs

from . import noise as obs_noise
from .checks import _checked, _checked_mask, _checked_modes, _episode_indices
from .scenarios.base import Scenario

#: what a simulated human does when its game solve fails (``BatchedSimulation(human_on_failure=...)``)
HUMAN_ON_FAILURE = ("brake", "unconverged_plan")
#: violations of a state bound smaller than this (state units) are left alone: equilibrium plans
#: meet their bounds to the solver's tolerance (about 1e-9 here) and are applied as they are
BOUND_TOLERANCE = 1e-6

Tensor = torch.Tensor


@dataclass
class StepResult:
    rewards: Tensor  # (B, N): minus each player's stage cost
    truncated: Tensor  # (B,) bool: the episode reached scenario.episode_steps transitions
    solver_converged: Tensor  # (B,) bool: the internal players' solve of this step converged
    solver_iterations: Tensor  # (B,)


class BatchedSimulation:
    """The simulation state of B episodes; see the module docstring.

    Args:
        scenario: the scenario.
        batch_size: number of episodes B.
        external: indices of the players whose controls the caller provides (default: the robot).
        solver_options: options of the internal players' game solves.
        device: torch device of the simulation.
        human_on_failure: ``"brake"`` or ``"unconverged_plan"`` (see the module docstring).
        warm_start_shift: stages the previous solution is advanced by to warm-start the next.
        observation_noise: standard deviation of the observation noise per observed feature
            (``scenario.observed``, in its units), or one number for all; 0: exact observations.
    """

    def __init__(self, scenario: Scenario, batch_size: int, external: tuple[int, ...] | None = None,
                 solver_options: SolverOptions | None = None, device: str | torch.device = "cpu",
                 human_on_failure: str = "brake", warm_start_shift: int = 1, observation_noise=0.0):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if human_on_failure not in HUMAN_ON_FAILURE:
            raise ValueError(f"human_on_failure must be one of {HUMAN_ON_FAILURE}, got {human_on_failure!r}")
        if warm_start_shift not in (0, 1):
            raise ValueError(f"warm_start_shift must be 0 or 1, got {warm_start_shift!r}")
        self.human_on_failure = human_on_failure
        self.warm_start_shift = warm_start_shift
        self.noise_std = obs_noise.noise_std(scenario, observation_noise)  #: ``(F,)``
        self.noise: Tensor | None = None  #: ``(B, steps + 1, F)`` this episode's draws (noisy only)
        self.scenario = scenario
        self.game = scenario.game
        self.B = batch_size
        self.external = tuple(sorted(set((scenario.robot,) if external is None else external)))
        for p in self.external:
            if not 0 <= p < scenario.num_players:
                raise ValueError(f"external player {p} is not a player of {scenario.name!r} (0..{scenario.num_players - 1})")
        self.internal = tuple(p for p in range(scenario.num_players) if p not in self.external)
        self.solver_options = solver_options or SolverOptions()
        self.device = torch.device(device)
        st = self.game.structure
        self._uoff = st.uoff
        self.times = torch.zeros(batch_size, dtype=torch.long, device=self.device)
        self.states: Tensor | None = None

    # -- episode -----------------------------------------------------------------------------
    def reset(self, rng, x0: np.ndarray | None = None, theta: np.ndarray | None = None,
              modes: np.ndarray | None = None) -> None:
        """Start B new episodes; initial states and parameters from the scenario unless given.

        ``rng``: one ``numpy.random.Generator`` that draws the whole batch, or a sequence of B
        generators, episode ``i`` drawn from the ``i``-th alone as a batch of one would be (so it
        is what a single environment seeded like it gives). ``modes (B,)`` (integers in
        ``0..len(scenario.mode_names) - 1``) fixes the prior mode each episode's parameters are
        drawn from; ``theta`` given without ``modes`` gets the modes the scenario assigns to it
        (``scenario.mode_of``). Given both, ``modes`` is taken as the label of ``theta`` as it
        is. Invalid options raise ``ValueError``.
        """
        B = self.B
        self._check_noise_rng(rng)
        x0, theta, modes = self._episodes(rng, B, x0, theta, modes)
        self.theta = torch.as_tensor(theta, dtype=torch.float64, device=self.device)
        self.modes = torch.as_tensor(modes, dtype=torch.long, device=self.device)
        steps = self.scenario.episode_steps
        self.states = torch.zeros(B, steps + 1, self.game.state_dim, dtype=torch.float64, device=self.device)
        self.controls = torch.zeros(B, steps, self.game.control_dim, dtype=torch.float64, device=self.device)
        self.states[:, 0] = torch.as_tensor(x0, dtype=torch.float64, device=self.device)
        self.times = torch.zeros(B, dtype=torch.long, device=self.device)
        self.warm = None
        self.fallbacks = torch.zeros(B, dtype=torch.long, device=self.device)
        self.clipped = torch.zeros(B, dtype=torch.long, device=self.device)
        self.limited = torch.zeros(B, dtype=torch.long, device=self.device)
        self.last_solution = None
        self.min_distance = self.pair_distances(self.states[:, 0])
        self.in_contact = self.scenario.contact(self.states[:, 0])
        self.contact_steps = torch.zeros(B, dtype=torch.long, device=self.device)
        self.noise = self._draw_noise(rng, B) if self.noisy else None

    @property
    def noisy(self) -> bool:
        """Observations are noisy (some ``noise_std`` > 0)."""
        return bool((self.noise_std > 0).any())

    def _check_noise_rng(self, rng) -> None:
        if self.noisy and rng is None:  # before any state changes
            raise ValueError("noisy observations need a generator to draw the noise from; got rng=None")

    def _draw_noise(self, rng, n: int) -> Tensor:
        """Noise ``(n, steps + 1, F)`` of ``n`` episodes, each from a stream spawned from its generator."""
        z = obs_noise.draw(obs_noise.streams(rng, n), self.scenario.episode_steps + 1, self.noise_std)
        return torch.as_tensor(z, dtype=torch.float64, device=self.device)

    def reset_episodes(self, episodes, rng, x0: np.ndarray | None = None, theta: np.ndarray | None = None,
                       modes: np.ndarray | None = None) -> None:
        """Restart the episodes ``episodes`` (indices or a boolean mask ``(B,)``) while the others
        go on: new initial states and parameters (from ``rng`` as in ``reset``, one generator or
        one per restarted episode; ``x0``, ``theta``, ``modes`` one row per restarted episode),
        time index 0, counters cleared, and their next solve cold."""
        if self.states is None:
            raise RuntimeError("call reset() before reset_episodes()")
        idx = _episode_indices(episodes, self.B)
        if not len(idx):
            return
        self._check_noise_rng(rng)
        x0, theta, modes = self._episodes(rng, len(idx), x0, theta, modes)
        dev, i = self.device, torch.as_tensor(idx, dtype=torch.long, device=self.device)
        self.theta[i] = torch.as_tensor(theta, dtype=torch.float64, device=dev)
        self.modes[i] = torch.as_tensor(modes, dtype=torch.long, device=dev)
        self.states[i] = 0.0
        self.controls[i] = 0.0
        self.states[i, 0] = torch.as_tensor(x0, dtype=torch.float64, device=dev)
        self.times[i] = 0
        for counter in (self.fallbacks, self.clipped, self.limited, self.contact_steps):
            counter[i] = 0
        self.min_distance[i] = self.pair_distances(self.states[i, 0])
        self.in_contact[i] = self.scenario.contact(self.states[i, 0])
        if self.noisy:
            self.noise[i] = self._draw_noise(rng, len(idx))
        if self.warm is not None:  # the restarted episodes' next solve starts cold
            valid = torch.ones(self.B, dtype=torch.bool, device=dev) if self.warm.valid is None else self.warm.valid.clone().bool()
            valid[i] = False
            self.warm = type(self.warm)(self.warm.U, self.warm.slacks, self.warm.multipliers, valid)

    def _episodes(self, rng, n: int, x0, theta, modes):
        """``(x0, theta, modes)`` of ``n`` episodes, validated, drawn where not given (see ``reset``)."""
        sc = self.scenario
        if modes is not None:
            modes = _checked_modes(modes, n, sc.mode_names)
        if theta is not None:
            theta = _checked(theta, (n, self.game.param_dim), "theta")
        if x0 is not None:
            x0 = _checked(x0, (n, self.game.state_dim), "x0")
        if rng is None or isinstance(rng, np.random.Generator):  # None: everything is given, nothing drawn
            return self._draw(rng, n, x0, theta, modes)
        rngs = list(rng)
        if len(rngs) != n or not all(isinstance(g, np.random.Generator) for g in rngs):
            raise ValueError(f"rng must be a numpy Generator or a sequence of {n} of them (one per episode), "
                             f"got {type(rng).__name__} of {len(rngs)}")
        rows = [self._draw(g, 1, *(None if v is None else v[i : i + 1] for v in (x0, theta, modes)))
                for i, g in enumerate(rngs)]
        return tuple(np.concatenate([r[j] for r in rows]) for j in range(3))

    def _draw(self, rng: np.random.Generator, n: int, x0, theta, modes):
        """``(x0, theta, modes)`` of ``n`` episodes, the ones not given drawn from ``rng``."""
        sc = self.scenario
        if theta is None:
            theta, modes = sc.sample_parameters(rng, n, modes=modes)
        theta = _checked(theta, (n, self.game.param_dim), "theta")
        modes = sc.mode_of(theta) if modes is None else _checked_modes(modes, n, sc.mode_names)
        if x0 is None:
            x0 = sc.sample_initial_states(rng, n, theta)
        x0 = _checked(x0, (n, self.game.state_dim), "x0")
        lo, hi = self.state_bounds
        bad = (x0 < lo - BOUND_TOLERANCE) | (x0 > hi + BOUND_TOLERANCE)
        if bad.any():
            e, c = np.argwhere(bad)[0]
            names = [f"{sc.player_names[i]}.{c_}" for i, d in enumerate(self.game.dynamics.subsystems)
                     for c_ in (d.state_names or [str(k) for k in range(d.state_dim)])]
            raise ValueError(f"x0 of episode {e} is outside the state bounds of {sc.name!r}: "
                             f"{names[c]} = {float(x0[e, c])!r}, bounds [{lo[c]}, {hi[c]}]")
        return x0, theta, modes

    @property
    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The joint state's bounds ``(lo (n,), hi (n,))``: the players' models' (``inf`` where unbounded)."""
        subs = self.game.dynamics.subsystems
        return (np.concatenate([np.asarray(d.state_lower, dtype=np.float64) for d in subs]),
                np.concatenate([np.asarray(d.state_upper, dtype=np.float64) for d in subs]))

    @property
    def t(self) -> int:
        """The common time index of episodes in lockstep (``times`` when they differ)."""
        t = self.times[0]
        if not bool((self.times == t).all()):
            raise RuntimeError("the episodes are at different times (some were restarted); read sim.times")
        return int(t)

    @property
    def state(self) -> Tensor:
        """The current joint states ``(B, n)``, each episode's at its own time index."""
        return self.states[torch.arange(self.B, device=self.device), self.times]

    @property
    def truncated(self) -> Tensor:
        """``(B,)`` bool: the episode has had its ``scenario.episode_steps`` transitions."""
        return self.times >= self.scenario.episode_steps

    @property
    def done(self) -> bool:
        """Every episode has had its ``scenario.episode_steps`` transitions."""
        return bool(self.truncated.all())

    def pair_distances(self, x: Tensor) -> Tensor:
        """Distances ``(B, N, N)`` between the players' positions (``inf`` on the diagonal)."""
        p = self.scenario.positions(x)
        d = (p[:, :, None] - p[:, None, :]).norm(dim=-1)
        return d + torch.diag(torch.full((p.shape[1],), float("inf"), dtype=d.dtype, device=d.device))

    # -- stepping ------------------------------------------------------------------------------
    def internal_controls(self) -> tuple[Tensor, Tensor, Tensor]:
        """Joint controls ``(B, m)`` of the internal players (zeros elsewhere) from one batched
        solve, with the converged mask and iterations."""
        x = self.state
        u = torch.zeros(self.B, self.game.control_dim, dtype=torch.float64, device=self.device)
        if not self.internal:
            ones = torch.ones(self.B, dtype=torch.bool, device=self.device)
            return u, ones, torch.zeros(self.B, dtype=torch.long, device=self.device)
        sol = solve(self.game, x, self.theta, warm_start=self.warm, options=self.solver_options)
        ok = sol.converged
        plan = sol.controls[:, 0]
        safe = self.scenario.safe_controls(x)
        for p in self.internal:
            sl = slice(self._uoff[p], self._uoff[p + 1])
            fallback = safe[:, sl]
            if self.human_on_failure == "unconverged_plan":  # the unconverged plan within the bounds, if finite
                mine = plan[:, sl]
                bounded = self.game.dynamics.subsystems[p].clip_control(mine)
                fallback = torch.where(torch.isfinite(mine).all(-1, keepdim=True), bounded, fallback)
            u[:, sl] = torch.where(ok[:, None], plan[:, sl], fallback)
        self.last_solution = sol
        self.warm = shift_warm_start(self.game, sol, steps=self.warm_start_shift)  # unconverged instances start cold
        return u, ok, sol.iterations

    def step(self, external_controls: dict[int, Tensor | np.ndarray] | None = None, active=None) -> StepResult:
        """Advance the B episodes by one step; ``external_controls[p]: (B, m_p)`` for each external
        player. ``active`` (a boolean mask ``(B,)``, default all): only these episodes advance; the
        others (just restarted by a vector environment's autoreset) keep their state, time and
        counters, get zero rewards and ignore their controls, and their next solve starts cold.
        The humans' solve is one batched solve over all B episodes either way."""
        if self.states is None:
            raise RuntimeError("call reset() before step()")
        act = torch.ones(self.B, dtype=torch.bool, device=self.device) if active is None else _checked_mask(active, self.B, self.device)
        over = self.truncated & act
        if over.any():
            raise RuntimeError(f"episodes {over.nonzero().flatten().tolist()} are over after {self.scenario.episode_steps} "
                               f"steps; call reset() or reset_episodes()")
        external_controls = external_controls or {}
        missing = set(self.external) - set(external_controls)
        unknown = set(external_controls) - set(self.external)
        if missing or unknown:
            raise ValueError(f"step() needs controls for the external players {list(self.external)}; "
                             f"missing {sorted(missing)}, not external {sorted(unknown)}")
        u, ok, iters = self.internal_controls()
        for p, a in external_controls.items():
            sl = slice(self._uoff[p], self._uoff[p + 1])
            a = _checked(a, (self.B, sl.stop - sl.start), f"controls of player {p} ({self.scenario.player_names[p]})")
            u[:, sl] = torch.as_tensor(a, dtype=torch.float64, device=self.device)
        u = self.limit_controls(u, act)
        x_next = self.game.dynamics.step(self.state, u)
        rewards = -stage_costs(self.game, x_next, u, self.theta)
        if active is None:
            rows, x_new = torch.arange(self.B, device=self.device), x_next
        else:  # the inactive episodes stay where they are, their next solve cold
            rows, x_new = act.nonzero().flatten(), x_next[act]
            rewards = torch.where(act[:, None], rewards, torch.zeros_like(rewards))
            if self.warm is not None:
                valid = act.clone() if self.warm.valid is None else self.warm.valid.bool() & act
                self.warm = type(self.warm)(self.warm.U, self.warm.slacks, self.warm.multipliers, valid)
        self.fallbacks[rows] += (~ok[rows]).long()
        self.controls[rows, self.times[rows]] = u[rows]
        self.times[rows] += 1
        self.states[rows, self.times[rows]] = x_new
        self.min_distance[rows] = torch.minimum(self.min_distance[rows], self.pair_distances(x_new))
        self.in_contact[rows] = self.scenario.contact(x_new)
        self.contact_steps[rows] += self.in_contact[rows].long()
        return StepResult(rewards, self.truncated & act, ok, iters)

    def limit_controls(self, u: Tensor, counted: Tensor | None = None) -> Tensor:
        """Every player's controls ``(B, m)`` limited to what its state allows: its control box,
        and the state bounds of its model (``Dynamics.limit_control``: a speed stays within its
        limits, no reversing where the model has none), acting only on violations larger than
        ``BOUND_TOLERANCE``. One model of the world: the simulation obeys the bounds the game's
        players plan within. The external players' limited steps are counted in ``clipped``, the
        internal ones' (a human following an unconverged plan) in ``limited``; ``counted`` (a
        boolean mask ``(B,)``, default all) selects the episodes whose counters grow."""
        x = self.state
        out = u.clone()
        for p, dyn in enumerate(self.game.dynamics.subsystems):
            su, sx = slice(self._uoff[p], self._uoff[p + 1]), self.scenario.state_slice(p)
            lim, changed = dyn.limit_control(x[:, sx], u[:, su], BOUND_TOLERANCE)
            out[:, su] = lim
            if counted is not None:
                changed = changed & counted
            if p in self.external:
                self.clipped += changed.long()
            else:
                self.limited += changed.long()
        return out

    # -- observations ----------------------------------------------------------------------------
    def observation(self, observer: int | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """What ``observer`` (a player; default the robot) senses now: ``(state (B, n), features
        (B, W, F), before (B, n), valid (B,))`` as in ``state`` and ``window``, with the other
        players' observed components noisy where the simulation has observation noise (one draw
        per step and component, the same in all three parts); exact otherwise."""
        if not self.noisy:
            return (self.state, *self.window())
        p = self.scenario.robot if observer is None else observer
        seen = obs_noise.add_noise(self.scenario, self.states, self.noise, p)
        rows = torch.arange(self.B, device=self.device)
        return (seen[rows, self.times], *self.window(seen))

    def window(self, states: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """The fixed-lag buffer of inference at time t.

        Returns ``features (B, W, F)`` of the states ``x_{t-W+1} .. x_t`` (front-padded with
        ``x_0`` while ``t < W - 1``), the joint state just before the window ``x_{t-W}``
        (``x_0`` while ``t < W``) and ``valid (B,)`` = ``min(t, W)``, the number of observed
        transitions; the window is complete when ``valid == W``. ``states``: histories to cut it
        from in place of the true ``states`` (``observation``'s noisy ones).
        """
        states = self.states if states is None else states
        W, t = self.scenario.window, self.times
        rows = torch.arange(self.B, device=self.device)
        idx = (t[:, None] + torch.arange(-W + 1, 1, device=self.device)).clamp(min=0)  # (B, W)
        feats = self.scenario.observe(states[rows[:, None], idx])
        before = states[rows, (t - W).clamp(min=0)]
        valid = t.clamp(max=W)
        return feats, before, valid
