"""The on-ramp merge: a human merging into the robot's lane, ahead of it or behind it.

Two 1-D double integrators (position [m] along the road, speed [m/s]; acceleration [m/s^2]):
the robot (player 0) drives in the main lane (``y = 0``); the human (player 1) comes up an
on-ramp, a parallel lane at ``y = -ramp_offset`` (8 m: separated from the main lane, so that
side by side on the ramp is never the closest the two come) that tapers smoothly into the main
lane around the merge point ``x = 0``::

    y_h(x) = -ramp_offset * sigmoid(-x / taper)

The human's hidden parameter is its *merge preference* ``lead`` [m]: once merged it wants to
sit ``lead`` meters ahead of the robot (``lead > 0``: it cuts in; ``lead < 0``: it yields).
Both players track a speed and share the responsibility for keeping apart::

    J_robot = sum_t (v^r - v_ref)^2 + 0.1 (a^r)^2 + w_c C(x^r, x^h)
    J_human = sum_t (v^h - v_des)^2 + 0.1 (a^h)^2 + w_c C(x^r, x^h)
              + w_o sigmoid(x^h / taper) (x^h - x^r - lead)^2

with ``C = max(0, r - d)^3`` of the distance ``d = sqrt((x^r - x^h)^2 + (k y_h(x^h))^2)`` (the
lateral offset stretched by ``k = 3`` so that side by side in adjacent lanes is no conflict)
and everything at the stage's next state. Every term but the two quadratic ones is a plain
torch function with derivatives by ``torch.func`` (``AutoCost``, ``solver/autodiff.py``): this
scenario is the worked example of a game written without hand-written derivatives.

Priors: ``lead`` from the equal-weight mixture of ``N(-10, 1.5^2)`` ("behind", yielding) and
``N(+10, 1.5^2)`` ("ahead", cutting in), clamped to the hidden box ``[-15, 15]``; ``v_ref`` and
``v_des`` are known, ``U(11, 13)`` each. Initial states: robot at ``U(-60, -40)`` m, human
``U(-10, 10)`` m from the robot, both at their speeds plus ``N(0, 0.5^2)``. ``dt = 0.2`` s,
horizon 15 stages (3 s), speeds in ``[0, 20]``, accelerations in ``[-5, 5]``; episodes of 40
transitions (8 s: the merge happens around 3-5 s), inference windows of 10 steps of all four
state components. Mode labels: 0 = behind, 1 = ahead. All numbers are ours (no reference).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np
import torch
from bayes_inverse.solver import (
    AutoCost,
    ControlEffort,
    DoubleIntegrator,
    ParameterLayout,
    PlayerSpec,
    TrajectoryGame,
    speed_tracking,
    xs,
)

from .base import ObservedComponent, Scenario


@dataclass(frozen=True)
class MergeConfig:
    dt: float = 0.2  #: [s]
    horizon: int = 15
    max_speed: float = 20.0  #: [m/s]
    max_accel: float = 5.0  #: [m/s^2]
    control_weight: float = 0.1
    ramp_offset: float = 8.0  #: [m], lateral distance of the ramp lane (a separated ramp)
    taper: float = 5.0  #: [m], length scale of the ramp's taper and of the preference's onset
    lateral_stretch: float = 3.0  #: ``k`` of the conflict distance
    radius: float = 8.0  #: [m], conflict distance ``r``
    collision_weight: float = 5.0
    order_weight: float = 0.5
    preference_onset: float = -30.0  #: [m], where the human starts to care about its place (sigmoid centre)
    lead_modes: tuple[float, float] = (-10.0, 10.0)  #: [m], behind / ahead
    lead_std: float = 1.5  #: [m]
    lead_box: float = 15.0  #: [m], ``|lead| <=``
    speed_range: tuple[float, float] = (11.0, 13.0)  #: [m/s], v_ref and v_des
    robot_start: tuple[float, float] = (-60.0, -40.0)  #: [m]
    human_offset: tuple[float, float] = (-10.0, 10.0)  #: [m], human start minus robot start
    initial_speed_noise: float = 0.5  #: [m/s]
    episode_steps: int = 40
    window: int = 10


PARAMETERS = ParameterLayout.of(("v_ref", 1, "robot"), ("v_des", 1, "human"), ("lead", 1, "human"))


def ramp_offset(x, cfg: MergeConfig):
    """Lateral position ``y_h(x)`` [m] of the ramp at road position ``x`` (numpy or torch)."""
    if isinstance(x, torch.Tensor):
        return -cfg.ramp_offset * torch.sigmoid(-x / cfg.taper)
    return -cfg.ramp_offset / (1.0 + np.exp(np.asarray(x) / cfg.taper))


def _conflict(y, p, cfg: MergeConfig):
    """``max(0, r - d)^3``; ``y = (x_robot, x_human)``."""
    lateral = cfg.lateral_stretch * ramp_offset(y[1], cfg)
    d = torch.sqrt((y[0] - y[1]) ** 2 + lateral**2 + 1e-9)
    return torch.clamp(cfg.radius - d, min=0.0) ** 3


def _preference(y, p, cfg: MergeConfig):
    """``sigmoid(x_h / taper) (x_h - x_r - lead)^2``; ``y = (x_robot, x_human)``, ``p = (lead,)``."""
    return torch.sigmoid((y[1] - cfg.preference_onset) / (2 * cfg.taper)) * (y[1] - y[0] - p[0]) ** 2


def make_merge_game(cfg: MergeConfig = MergeConfig()) -> TrajectoryGame:
    dyn = DoubleIntegrator(
        dim=1, dt=cfg.dt, state_lower=(-np.inf, 0.0), state_upper=(np.inf, cfg.max_speed),
        control_lower=(-cfg.max_accel,), control_upper=(cfg.max_accel,),
    )
    positions = xs(0, 0) + xs(1, 0)
    conflict = AutoCost(cfg.collision_weight, fn=partial(_conflict, cfg=cfg), vars=positions)
    lead = PARAMETERS.indices(("human.lead",))
    robot = PlayerSpec("robot", dyn, (speed_tracking(0, 0, velocity=1), ControlEffort.of(0, 1, cfg.control_weight), conflict))
    human = PlayerSpec("human", dyn, (
        speed_tracking(1, 1, velocity=1),
        ControlEffort.of(1, 1, cfg.control_weight),
        conflict,
        AutoCost(cfg.order_weight, fn=partial(_preference, cfg=cfg), vars=positions, params=lead),
    ))
    return TrajectoryGame.from_players(cfg.horizon, (robot, human), PARAMETERS)


class MergeScenario(Scenario):
    name = "merge"
    env_name = "Merge"  #: Gymnasium id ``BayesInverse/Merge-v<version>``
    dataset_episodes = (700, 560)
    vae_defaults = {"latent_dim": 1}  #: the hidden preference is one number
    mode_names = ("behind", "ahead")
    #: [m], a vehicle's length: contact when the two positions (``positions``: the human on its
    #: ramp's curve) are closer than it; side by side in the two lanes (8 m apart) is none
    contact_distance = 5.0
    contact_definition = ("the robot and the human closer than a vehicle length (5 m) in the plane, the "
                          "human on the ramp's curve (side by side in the two lanes is no contact)")

    def __init__(self, config: MergeConfig | None = None):
        self.settings = cfg = config or MergeConfig()
        self.game = make_merge_game(cfg)
        self.robot = 0
        self.player_names = ("robot", "human")
        self.hidden_keys = ("human.lead",)
        self.hidden_low, self.hidden_high = np.array([-cfg.lead_box]), np.array([cfg.lead_box])
        self.episode_steps = cfg.episode_steps
        self.window = cfg.window
        self.observed = (ObservedComponent(0, 0, "robot.p"), ObservedComponent(0, 1, "robot.v"),
                         ObservedComponent(1, 0, "human.p"), ObservedComponent(1, 1, "human.v"))

    def sample_parameters(self, rng: np.random.Generator, batch: int, modes: np.ndarray | None = None):
        cfg = self.settings
        if modes is None:
            modes = (rng.random(batch) >= 0.5).astype(np.int64)
        lead = np.clip(np.asarray(cfg.lead_modes)[modes] + cfg.lead_std * rng.standard_normal(batch),
                       -cfg.lead_box, cfg.lead_box)
        speeds = rng.uniform(*cfg.speed_range, (batch, 2))
        return np.concatenate((speeds, lead[:, None]), 1), modes

    def initial_state_box(self):
        cfg = self.settings
        (r0, r1), (h0, h1) = cfg.robot_start, cfg.human_offset
        return np.array([r0, 0.0, r0 + h0, 0.0]), np.array([r1, cfg.max_speed, r1 + h1, cfg.max_speed])

    def parameter_box(self):
        cfg = self.settings
        (v0, v1), lead = cfg.speed_range, cfg.lead_box
        return np.array([v0, v0, -lead]), np.array([v1, v1, lead])

    def sample_initial_states(self, rng: np.random.Generator, batch: int, theta: np.ndarray | None = None) -> np.ndarray:
        cfg = self.settings
        if theta is None:
            theta, _ = self.sample_parameters(rng, batch)
        x = np.zeros((batch, 4))
        x[:, 0] = rng.uniform(*cfg.robot_start, batch)
        x[:, 2] = x[:, 0] + rng.uniform(*cfg.human_offset, batch)
        noise = cfg.initial_speed_noise * rng.standard_normal((batch, 2))
        x[:, [1, 3]] = np.clip(theta[:, :2] + noise, 0.0, cfg.max_speed)
        return x

    def positions(self, states):
        """Planar positions ``(..., 2, 2)``: the robot at ``(x, 0)``, the human at ``(x, y_h(x))``."""
        xr, xh = states[..., 0], states[..., 2]
        if isinstance(states, torch.Tensor):
            zero = torch.zeros_like(xr)
            return torch.stack((torch.stack((xr, zero), -1), torch.stack((xh, ramp_offset(xh, self.settings)), -1)), -2)
        return np.stack((np.stack((xr, np.zeros_like(xr)), -1), np.stack((xh, ramp_offset(xh, self.settings)), -1)), -2)

    def trial_settings(self, gt_states, modes):
        """The study's settings are the true modes: ``"behind"`` (the human yields) and ``"ahead"``
        (it cuts in), so that the study also reports the collision threshold of the GT trials."""
        return np.asarray(self.mode_names)[np.asarray(modes, dtype=np.int64)]

    def window_groups(self, start, theta):
        """The base groups, and whether the window ends before the human can have merged (step 15, 3 s)."""
        groups = super().window_groups(start, theta)
        early = np.asarray(start) + self.window <= 15
        groups["before the merge (ends by step 15)"] = early
        groups["around or after the merge"] = ~early
        return groups

    def draw(self, ax, states, theta, overlays):
        """Both lanes and the taper, the vehicles with trails and speeds, the true preference, and
        ``overlays["belief"]`` (samples of ``lead``) as an inset histogram."""
        from ..rendering import COLORS

        cfg = self.settings
        states = np.asarray(states)
        P = self.positions(states)  # (t+1, 2, 2)
        centre = P[-1, :, 0].mean()
        lo, hi = centre - 40.0, centre + 40.0
        x = np.linspace(lo, hi, 200)
        ax.set_facecolor("#c9d9b8")
        ramp = ramp_offset(x, cfg)
        ax.fill_between(x, -2.0, 2.0, color="#6b6b6b", lw=0, zorder=0)
        ax.fill_between(x, ramp - 2.0, np.minimum(ramp + 2.0, -2.0), color="#6b6b6b", lw=0, zorder=0)
        ax.plot(x, np.full_like(x, 2.0), color="white", lw=2, zorder=1)
        ax.plot(x, np.minimum(ramp - 2.0, -2.0), color="white", lw=2, zorder=1)
        for i, who in enumerate(self.player_names):
            colour = COLORS["robot" if i == self.robot else "human"]
            ax.plot(P[:, i, 0], P[:, i, 1], color=colour, lw=1.5, alpha=0.6, zorder=2)
            ax.add_patch(_vehicle(P[-1, i], colour))
            ax.text(P[-1, i, 0], P[-1, i, 1] + 1.4, f"{who} {states[-1, 2 * i + 1]:.1f} m/s", ha="center", fontsize=8, zorder=4)
        lead = float(self.param(np.asarray(theta), "human.lead")[0])
        ax.text(lo + 1, 8, f"t = {len(states) - 1}   true merge preference {lead:+.1f} m "
                f"({self.mode_names[int(lead > 0)]})", fontsize=8, zorder=4)
        belief = overlays.get("belief")
        if belief is not None:
            inset = ax.inset_axes((0.05, 0.05, 0.35, 0.3))
            inset.hist(np.asarray(belief).reshape(-1), bins=30, range=(-cfg.lead_box, cfg.lead_box), color="#1f77b4",
                       weights=overlays.get("belief_weights"))
            inset.axvline(lead, color=COLORS["human"])
            inset.set_yticks([])
            inset.tick_params(labelsize=6)
        ax.set_xlim(lo, hi)
        ax.set_ylim(-14, 10)
        ax.set_xticks([])
        ax.set_yticks([])


def _vehicle(p, colour):
    from matplotlib.patches import Rectangle

    return Rectangle((p[0] - 2.25, p[1] - 0.9), 4.5, 1.8, color=colour, zorder=3)
