"""What a driving scenario declares, and the pieces every scenario shares.

A ``Scenario`` is the data the rest of the project reads instead of hard-coding roles:

- the game it induces (``game``: players, dynamics, costs, constraints, parameter layout) and
  which player is the robot (``robot``);
- the hidden parameters (``hidden_keys``: blocks of the game's parameter layout the robot does
  not know), their prior (``sample_parameters``: a mixture of the modes ``mode_names``;
  ``mode_of`` labels given parameters) and their box (``hidden_low/high``, where decoders and
  estimators stay);
- the initial-state distribution (``sample_initial_states``);
- what the robot observes of the players (``observed``: ``(player, state component)`` pairs per
  time step) and over how many steps inference looks (``window``);
- the episode length (``episode_steps`` transitions, so ``episode_steps + 1`` states);
- a safe fallback control per player (``safe_controls``: used when a game solve fails).

Seeding: samplers take a ``numpy.random.Generator``; nothing draws from global state.
``config()`` is a JSON-able description that datasets and checkpoints store and check.
"""
from __future__ import annotations

import abc
import dataclasses
import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from bayes_inverse.solver import TrajectoryGame


def jsonable(obj: Any) -> Any:
    """Dataclasses, tuples and numbers -> plain JSON-able values."""
    if dataclasses.is_dataclass(obj):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def check_renderer(scenario: Scenario, renderer: str) -> None:
    if renderer not in scenario.renderers:
        raise ValueError(f"renderer must be one of {list(scenario.renderers)} for the {scenario.name!r} "
                         f"scenario, got {renderer!r}")


@dataclass(frozen=True)
class ObservedComponent:
    player: int
    component: int
    name: str


class Scenario(abc.ABC):
    """Base class; concrete scenarios set the attributes below in ``__init__``."""

    name: str
    #: the environments' ids: Gymnasium ``BayesInverse/<env_name>-v<version>``, PettingZoo
    #: ``bayes_inverse/<name>-v<version>`` (registered for every entry of ``SCENARIOS``);
    #: empty: ``name`` in CamelCase
    env_name: str = ""
    version: int = 0
    #: ``(episodes, training episodes)`` of a dataset of this scenario by default
    dataset_episodes: tuple[int, int] = (100, 80)
    #: the VAE's configuration for this scenario: ``VAEConfig`` entries other than its defaults
    vae_defaults: dict = {}  # a class-level default, never mutated
    game: TrajectoryGame
    robot: int
    player_names: tuple[str, ...]
    hidden_keys: tuple[str, ...]
    hidden_low: np.ndarray
    hidden_high: np.ndarray
    mode_names: tuple[str, ...]
    episode_steps: int
    window: int
    observed: tuple[ObservedComponent, ...]
    settings: Any  # the scenario's frozen config dataclass

    # -- derived ---------------------------------------------------------------------------
    @property
    def num_players(self) -> int:
        return len(self.game.players)

    @property
    def humans(self) -> tuple[int, ...]:
        return tuple(i for i in range(self.num_players) if i != self.robot)

    @property
    def state_dim(self) -> int:
        return self.game.state_dim

    @property
    def hidden_indices(self) -> tuple[int, ...]:
        return self.game.parameters.indices(self.hidden_keys)

    @property
    def hidden_dim(self) -> int:
        return len(self.hidden_indices)

    @property
    def feature_dim(self) -> int:
        return len(self.observed)

    def state_slice(self, player: int) -> slice:
        o = self.game.structure.xoff
        return slice(o[player], o[player + 1])

    def control_slice(self, player: int) -> slice:
        o = self.game.structure.uoff
        return slice(o[player], o[player + 1])

    def positions(self, states):
        """Player positions ``(..., N, d)`` of joint states ``(..., n)``: ``(px, py)`` of planar
        models, ``p`` of 1-D ones."""
        parts = []
        for i, d in enumerate(self.game.dynamics.subsystems):
            names = d.state_names
            comps = [names.index(c) for c in ("px", "py") if c in names] or [names.index("p")]
            o = self.game.structure.xoff[i]
            parts.append(states[..., [o + c for c in comps]])
        if isinstance(states, torch.Tensor):
            return torch.stack(parts, -2)
        return np.stack(parts, -2)

    def observe(self, states):
        """Observed features ``(..., F)`` of joint states ``(..., n)`` (numpy or torch)."""
        idx = [self.game.structure.xoff[c.player] + c.component for c in self.observed]
        return states[..., idx]

    # -- episode semantics ---------------------------------------------------------------------
    #: the robot touches another vehicle when their distance (``positions``) is below this
    #: (``contact``); ``None``: the scenario declares no contact
    contact_distance: float | None = None
    #: what ``contact`` means, in words (the docs' and ``info``'s)
    contact_definition: str = ""
    #: the robot has reached its goal when its position is within this of ``goal_position``
    #: at an episode's end (``info["is_success"]``); ``None``: the scenario has no goal
    goal_tolerance: float | None = None

    def contact(self, states):
        """Whether the robot touches another vehicle in joint states ``(..., n)`` (torch): bool
        ``(...,)``, true where the distance to the nearest other vehicle is below
        ``contact_distance`` (all false without one)."""
        if self.contact_distance is None:
            return torch.zeros(states.shape[:-1], dtype=torch.bool, device=states.device)
        p = self.positions(states)
        r = self.robot
        others = [i for i in range(self.num_players) if i != r]
        d = (p[..., others, :] - p[..., r : r + 1, :]).norm(dim=-1)
        return (d < self.contact_distance).any(-1)

    def goal_position(self, theta):
        """The robot's goal position ``(..., d)`` of parameter vectors ``(..., p)``, or ``None``
        where the scenario has no goal."""
        return None

    def goal_reached(self, states, theta):
        """Whether the robot is within ``goal_tolerance`` of its goal in joint states ``(B, n)``
        (torch) of parameters ``theta (B, p)``: bool ``(B,)``, or ``None`` without a goal."""
        goal = self.goal_position(theta)
        if goal is None or self.goal_tolerance is None:
            return None
        pos = self.positions(states)[..., self.robot, :]
        return (pos - goal.to(pos)).norm(dim=-1) <= self.goal_tolerance

    # -- to be provided ------------------------------------------------------------------------
    @abc.abstractmethod
    def sample_initial_states(self, rng: np.random.Generator, batch: int, theta: np.ndarray | None = None) -> np.ndarray:
        """Joint initial states ``(B, n)`` (some scenarios make them depend on ``theta``)."""

    def initial_state_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds ``(lo (n,), hi (n,))`` of the initial states ``sample_initial_states`` draws."""
        raise NotImplementedError(f"scenario {self.name!r} declares no initial_state_box: its observation space "
                                  f"and reset options cannot be bounded")

    def parameter_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds ``(lo (p,), hi (p,))`` of every parameter the prior draws (the hidden ones within
        ``hidden_low`` / ``hidden_high``)."""
        raise NotImplementedError(f"scenario {self.name!r} declares no parameter_box")

    def state_box(self, start: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Bounds ``(lo (n,), hi (n,))`` of every state an episode reaches from the initial states
        in ``start`` (default: ``initial_state_box``), each player held to its model's bounds
        (``Dynamics.reachable`` over ``episode_steps``). A reset's ``x0`` must lie in it; the
        observation space is ``state_box(state_box())``, what an episode from such an ``x0`` reaches."""
        lo0, hi0 = self.initial_state_box() if start is None else start
        lo, hi = [], []
        for i, d in enumerate(self.game.dynamics.subsystems):
            sl = self.state_slice(i)
            a, b = d.reachable(tuple(np.asarray(lo0, dtype=np.float64)[sl]), tuple(np.asarray(hi0, dtype=np.float64)[sl]),
                               self.episode_steps)
            lo.append(a)
            hi.append(b)
        return np.concatenate(lo).astype(np.float64), np.concatenate(hi).astype(np.float64)

    def sample_episodes(self, rng: np.random.Generator, batch: int, hidden: np.ndarray | None = None):
        """``(x0 (B, n), theta (B, p), modes (B,))``: parameters first, then initial states.
        ``hidden (B, h)``: the hidden entries to use in place of the prior's draws (e.g. another
        prior's); the known entries are drawn as always, the modes are ``mode_of`` these and the
        initial states are drawn for them."""
        theta, modes = self.sample_parameters(rng, batch)
        if hidden is not None:
            hidden = np.asarray(hidden, dtype=theta.dtype)
            if hidden.shape != (batch, self.hidden_dim) or not np.isfinite(hidden).all():
                raise ValueError(f"hidden must be finite of shape ({batch}, {self.hidden_dim}), got {hidden.shape}")
            theta = theta.copy()
            theta[:, list(self.hidden_indices)] = hidden
            modes = self.mode_of(theta)
        return self.sample_initial_states(rng, batch, theta), theta, modes

    @abc.abstractmethod
    def sample_parameters(self, rng: np.random.Generator, batch: int,
                          modes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``theta (B, p)`` with the hidden entries drawn from the prior, and mode labels ``(B,)``.

        The prior is a mixture with one component per entry of ``mode_names``, drawn with the
        weights ``mode_weights``; ``modes (B,)`` (integer labels) draws each sample from the given
        component instead of a random one.
        """

    @property
    def mode_weights(self) -> np.ndarray:
        """The prior's weight of each mode ``(K,)``, the probabilities ``sample_parameters`` draws
        the modes with (all modes equally likely unless a scenario overrides this)."""
        k = len(self.mode_names)
        return np.full(k, 1.0 / k)

    def mode_of(self, theta) -> np.ndarray:
        """Mode labels ``(B,)`` (int64) of parameter vectors ``theta (B, p)`` (numpy).

        The mode whose prior component makes the hidden entries most likely: each component
        is summarized by a diagonal Gaussian (the mean and standard deviation of the hidden
        entries ``sample_parameters`` draws for that mode; deterministic, computed once per
        scenario) and weighted by how often the prior draws the mode. Scenarios whose modes
        are not separable this way should override it.
        """
        return (self.mode_log_densities(theta) + self._mode_components()[2][None]).argmax(1).astype(np.int64)

    def mode_log_densities(self, theta) -> np.ndarray:
        """``(B, K)``: the log density of the hidden entries of ``theta (B, p)`` under each mode's
        diagonal-Gaussian summary (the one ``mode_of`` labels by)."""
        theta = np.asarray(theta, dtype=np.float64)
        if theta.ndim != 2 or theta.shape[1] != self.game.param_dim:
            raise ValueError(f"theta must have shape (B, {self.game.param_dim}), got {theta.shape}")
        mean, std, _ = self._mode_components()
        z = (theta[:, list(self.hidden_indices)][:, None, :] - mean[None]) / std[None]
        return -0.5 * (z**2).sum(-1) - np.log(std).sum(-1)[None] - 0.5 * self.hidden_dim * np.log(2 * np.pi)

    def _mode_components(self, samples: int = 4096) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per mode: mean and standard deviation ``(K, h)`` of the hidden entries and the log
        prior weight ``(K,)``, estimated from the scenario's own sampler with a fixed seed."""
        cached = self.__dict__.get("_mode_components_cache")
        if cached is not None:
            return cached
        rng = np.random.default_rng(0)
        k = len(self.mode_names)
        mean, std = np.zeros((k, self.hidden_dim)), np.zeros((k, self.hidden_dim))
        for m in range(k):
            theta, _ = self.sample_parameters(rng, samples, modes=np.full(samples, m, dtype=np.int64))
            h = self.hidden(np.asarray(theta, dtype=np.float64))
            mean[m], std[m] = h.mean(0), h.std(0)
        scale = np.broadcast_to(np.asarray(self.hidden_high, dtype=np.float64) - np.asarray(self.hidden_low, dtype=np.float64),
                                (self.hidden_dim,))
        std = np.maximum(std, 1e-6 * np.maximum(np.abs(scale), 1e-6))  # a component constant in an entry
        _, labels = self.sample_parameters(rng, samples * k)
        counts = np.bincount(np.asarray(labels, dtype=np.int64), minlength=k)[:k]
        with np.errstate(divide="ignore"):
            log_weight = np.log(counts / counts.sum())
        self._mode_components_cache = (mean, std, log_weight)
        return self._mode_components_cache

    def admissible_states(self, states: torch.Tensor, observer: int, margin: float = 0.005) -> torch.Tensor:
        """Joint states ``(B, n)`` (torch) with the players other than ``observer`` moved to the
        nearest state the scenario's game admits from its first stage on: here each within its
        model's state bounds (a speed a noisy observation put past a bound at the bound).
        Scenarios with state constraints of their own add them (the intersections: the lanes). For
        planning from noisy observations (``PlannerSettings.start_state = "admissible"``); an
        admissible state comes back as it is."""
        out = states.clone()
        for i, d in enumerate(self.game.dynamics.subsystems):
            if i == observer:
                continue
            sl = self.state_slice(i)
            lo = torch.as_tensor(d.state_lower, dtype=states.dtype, device=states.device)
            hi = torch.as_tensor(d.state_upper, dtype=states.dtype, device=states.device)
            out[:, sl] = torch.maximum(torch.minimum(out[:, sl], hi), lo)
        return out

    def safe_controls(self, states: torch.Tensor) -> torch.Tensor:
        """Fallback joint controls ``(B, m)``: every player brakes toward standstill, no steering."""
        out = []
        for i, d in enumerate(self.game.dynamics.subsystems):
            x = states[:, self.state_slice(i)]
            out.append(_brake(d, x))
        return torch.cat(out, -1)

    def max_deceleration_controls(self, states: torch.Tensor) -> torch.Tensor:
        """Joint controls ``(B, m)`` of a full brake: every player decelerates at the bound
        against its velocity (accelerating backwards at standstill, as the reference's
        emergency brake does), no steering."""
        out = []
        for i, d in enumerate(self.game.dynamics.subsystems):
            x = states[:, self.state_slice(i)]
            out.append(_brake(d, x, full=True))
        return torch.cat(out, -1)

    # -- identity ------------------------------------------------------------------------------
    def config(self) -> dict:
        return {"scenario": self.name, "version": self.version, "settings": jsonable(self.settings)}

    def check_config(self, config: dict, what: str = "data") -> None:
        """Raise ``ValueError`` if ``config`` (as stored with a dataset or checkpoint) is not ours."""
        mine = self.config()
        if json.dumps(config, sort_keys=True) != json.dumps(mine, sort_keys=True):
            theirs = config.get("scenario") if isinstance(config, dict) else None
            diff = _diff(config, mine)
            raise ValueError(
                f"{what} was made for scenario {theirs!r} with a different configuration than {self.name!r} "
                f"(differences: {diff[:5]})"
            )

    @classmethod
    def gym_id(cls) -> str:
        """The Gymnasium id ``BayesInverse/<env_name>-v<version>``."""
        name = cls.env_name or "".join(part.capitalize() for part in cls.name.split("_"))
        return f"BayesInverse/{name}-v{cls.version}"

    def param(self, theta, key: str):
        """The entries ``(..., size)`` of the parameter block ``key`` (``"human.goal"``, a key of
        ``game.parameters``) of parameter vectors ``(..., p)`` (numpy or torch)."""
        return theta[..., self.game.parameters.slice(key)]

    def draw(self, ax, states, theta, overlays: dict) -> None:
        """Draw the episode so far (``states (t+1, n)``, true ``theta (p,)``) on a Matplotlib
        axis, with the optional overlays of ``envs/rendering.py``."""
        raise NotImplementedError(f"the {self.name!r} scenario has no drawing")

    #: the renderers of this scenario's environments (their ``renderer=`` argument)
    renderers: tuple[str, ...] = ("matplotlib",)

    def make_renderer(self, renderer: str = "matplotlib", interactive: bool = False):
        """A frame renderer (``draw(states, theta, overlays) -> (H, W, 3) uint8``, ``clear()``,
        ``close()``): ``"matplotlib"`` draws with ``draw`` (``envs/rendering.py``)."""
        check_renderer(self, renderer)
        from ..rendering import EpisodeRenderer

        return EpisodeRenderer(self, interactive=interactive)

    #: the figures of this scenario's Monte Carlo study (names in ``evaluation/study.py``'s ``FIGURES``)
    study_figures: tuple[str, ...] = ()

    def trial_settings(self, gt_states, modes):
        """Labels ``(N,)`` of the paper's settings of this scenario's study for trials with GT
        trajectories ``gt_states (N, S+1, n)`` and true modes ``(N,)``, or ``None`` if it has
        none. A study with settings also reports the paper's collision threshold."""
        return None

    def window_groups(self, start, theta) -> dict:
        """Named boolean masks ``(N,)`` that group dataset windows (starting at step ``start (N,)``,
        of true parameters ``theta (N, p)``) by how much they can show, for inference reports:
        here whether the window starts before a full window of history exists."""
        early = start < self.window
        return {f"early (window starts before step {self.window})": early, "later": ~early}

    def hidden(self, theta):
        """The hidden entries ``(..., h)`` of full parameter vectors ``(..., p)``."""
        return theta[..., list(self.hidden_indices)]

    def known_parameters(self, theta):
        """What the robot knows of full parameter vectors ``(..., p)`` (numpy or torch): a copy
        with the hidden entries set to 0 (0 rather than NaN keeps infos comparable)."""
        out = theta.copy() if isinstance(theta, np.ndarray) else theta.clone()
        out[..., list(self.hidden_indices)] = 0
        return out

    def with_hidden(self, theta, hidden):
        """Copy of ``theta`` with its hidden entries replaced by ``hidden`` (torch)."""
        out = theta.clone()
        out[..., list(self.hidden_indices)] = hidden.to(out.dtype)
        return out


def _brake(dynamics, x: torch.Tensor, full: bool = False) -> torch.Tensor:
    """Decelerate at the bound toward zero speed, other controls zero (bicycles, double integrators);
    ``full``: at the bound against the velocity (``v >= 0``: the lower bound), whatever the speed."""
    m = dynamics.control_dim
    u = x.new_zeros(x.shape[0], m)
    names = dynamics.state_names
    ctrl = dynamics.control_names
    lo, hi = dynamics.control_lower, dynamics.control_upper
    if "v" in names and "a" in ctrl:  # bicycle / 1-D double integrator
        v = x[:, names.index("v")]
        j = ctrl.index("a")
        dt = getattr(dynamics, "dt", 0.1)
        u[:, j] = _full(v, lo[j], hi[j]) if full else torch.clamp(-v / dt, min=lo[j], max=hi[j])
    elif "vx" in names:  # planar double integrator
        dt = getattr(dynamics, "dt", 0.1)
        for vn, an in (("vx", "ax"), ("vy", "ay")):
            j = ctrl.index(an)
            v = x[:, names.index(vn)]
            u[:, j] = _full(v, lo[j], hi[j]) if full else torch.clamp(-v / dt, min=lo[j], max=hi[j])
    return u


def _full(v: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    return torch.where(v >= 0, torch.full_like(v, lo), torch.full_like(v, hi))


def _diff(a: Any, b: Any, path: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{path}.{k}" if path else str(k))
        return out
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]
