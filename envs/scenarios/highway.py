"""The 1-D highway: a robot in front of a human whose desired speed is hidden.

Two 1-D double integrators (position [m], speed [m/s]; acceleration [m/s^2]) in one lane, the
robot (player 0) in front, the human (player 1) behind. The front vehicle tracks its
reference speed; the rear vehicle tracks its desired speed and is responsible for keeping its
distance::

    J_robot = sum_t (v^r_{t+1} - v_ref)^2 + 0.1 (a^r_t)^2
    J_human = sum_t (v^h_{t+1} - v_des)^2 + 0.1 (a^h_t)^2 + w max(0, d - (p^r_{t+1} - p^h_{t+1}))^3

(``GapHinge``; defaults ``d = 10 m``, ``w = 1``), speeds in ``[0, 20]`` m/s, accelerations in
``[-8, 8]`` m/s^2, ``dt = 0.1`` s, horizon 15. The paper specifies the two players, the
responsibilities, the priors and the observations; the cost weights, limits and the initial
gap are ours.

Priors: ``v_ref ~ U(0, 20)`` (known to everyone); ``v_des`` (hidden) from the equal-weight
mixture of two unit-variance Gaussians at 30 % and 70 % of the 20 m/s maximum, clamped to
``[0, 20]`` (the hidden box). Initial states: robot at ``U(20, 40)`` m driving at ``v_ref``,
human at 0 m driving at ``v_des`` plus ``N(0, 1)`` m/s noise, clamped. When the robot is
faster the human drives at its desired speed and the window reveals it; when the robot is
slower the human is blocked and the window says little. Inference observes both speeds over
15 steps; episodes have 40 transitions. Mode labels: 0 = slow (6 m/s), 1 = fast (14 m/s).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from bayes_inverse.solver import (
    ControlEffort,
    DoubleIntegrator,
    GapHinge,
    ParameterLayout,
    PlayerSpec,
    TrajectoryGame,
    speed_tracking,
    xs,
)

from .base import ObservedComponent, Scenario


@dataclass(frozen=True)
class HighwayConfig:
    dt: float = 0.1  #: [s]
    horizon: int = 15
    max_speed: float = 20.0  #: [m/s]
    max_accel: float = 8.0  #: [m/s^2]
    control_weight: float = 0.1
    safe_gap: float = 10.0  #: [m]
    gap_weight: float = 1.0
    slow_mode: float = 0.3  #: fraction of max_speed
    fast_mode: float = 0.7  #: fraction of max_speed
    mode_std: float = 1.0  #: [m/s]
    initial_gap: tuple[float, float] = (20.0, 40.0)  #: [m], uniform
    initial_speed_noise: float = 1.0  #: [m/s], human's deviation from its desired speed
    episode_steps: int = 40
    window: int = 15


PARAMETERS = ParameterLayout.of(("v_ref", 1, "robot"), ("v_des", 1, "human"))


def make_highway_game(cfg: HighwayConfig = HighwayConfig()) -> TrajectoryGame:
    dyn = DoubleIntegrator(
        dim=1, dt=cfg.dt, state_lower=(-np.inf, 0.0), state_upper=(np.inf, cfg.max_speed),
        control_lower=(-cfg.max_accel,), control_upper=(cfg.max_accel,),
    )
    robot = PlayerSpec("robot", dyn, (speed_tracking(0, 0, velocity=1), ControlEffort.of(0, 1, cfg.control_weight)))
    human = PlayerSpec("human", dyn, (
        speed_tracking(1, 1, velocity=1),
        ControlEffort.of(1, 1, cfg.control_weight),
        GapHinge(cfg.gap_weight, front=xs(0, 0), rear=xs(1, 0), distance=cfg.safe_gap),
    ))
    return TrajectoryGame.from_players(cfg.horizon, (robot, human), PARAMETERS)


class HighwayScenario(Scenario):
    name = "highway"
    env_name = "Highway"  #: Gymnasium id ``BayesInverse/Highway-v<version>``
    #: dataset episodes (all, for training) of ``generate_dataset`` and the dataset CLI
    dataset_episodes = (770, 616)
    #: ``VAEConfig`` entries other than its defaults (see ``inference/vae.py``)
    vae_defaults = {"latent_dim": 1, "prediction_horizon": 20}

    study_figures = ("highway_study",)

    def draw(self, ax, states, theta, overlays):
        from ..rendering import draw_highway

        draw_highway(ax, self, states, theta, overlays)

    renderers = ("matplotlib", "highway-env")

    def make_renderer(self, renderer: str = "matplotlib", interactive: bool = False):
        """``"highway-env"``: highway-env's own graphics (``envs/highway_env_view.py``)."""
        if renderer != "highway-env":
            return super().make_renderer(renderer, interactive)
        from ..highway_env_view import HighwayEnvRenderer

        return HighwayEnvRenderer(self, interactive=interactive)

    def window_groups(self, start, theta):
        """The base groups, and whether the robot blocks the human (``v_ref < v_des``) or it drives freely."""
        groups = super().window_groups(start, theta)
        blocked = self.param(theta, "robot.v_ref")[:, 0] < self.param(theta, "human.v_des")[:, 0]
        groups["blocked (v_ref < v_des)"] = blocked
        groups["free (v_ref >= v_des)"] = ~blocked
        return groups
    mode_names = ("slow", "fast")
    #: [m], a vehicle's length (highway-env's): the human's front bumper meets the robot's rear
    #: one when the gap between their positions falls below it
    contact_distance = 5.0
    contact_definition = ("the gap from the human to the robot ahead of it (p_robot - p_human) below a "
                          "vehicle length (5 m): one lane, so a vehicle cannot pass through the other")

    def __init__(self, config: HighwayConfig | None = None):
        self.settings = cfg = config or HighwayConfig()
        self.game = make_highway_game(cfg)
        self.robot = 0
        self.player_names = ("robot", "human")
        self.hidden_keys = ("human.v_des",)
        self.hidden_low, self.hidden_high = np.array([0.0]), np.array([cfg.max_speed])
        self.episode_steps = cfg.episode_steps
        self.window = cfg.window
        self.observed = (ObservedComponent(0, 1, "robot.v"), ObservedComponent(1, 1, "human.v"))

    def contact(self, states):
        """The signed gap ``p_robot - p_human`` below a vehicle length (the human at the robot's
        bumper, or past it: in one lane it cannot be)."""
        return states[..., 0] - states[..., 2] < self.contact_distance

    def mode_means(self) -> np.ndarray:
        cfg = self.settings
        return np.array([cfg.slow_mode, cfg.fast_mode]) * cfg.max_speed

    def desired_speeds(self, rng: np.random.Generator, modes: np.ndarray) -> np.ndarray:
        """Desired speeds ``(B,)`` [m/s] drawn from the prior components ``modes (B,)``."""
        cfg = self.settings
        return np.clip(self.mode_means()[modes] + cfg.mode_std * rng.standard_normal(len(modes)), 0.0, cfg.max_speed)

    def sample_parameters(self, rng: np.random.Generator, batch: int, modes: np.ndarray | None = None):
        cfg = self.settings
        if modes is None:
            modes = (rng.random(batch) >= 0.5).astype(np.int64)
        v_des = self.desired_speeds(rng, modes)
        v_ref = rng.uniform(0.0, cfg.max_speed, batch)
        return np.stack((v_ref, v_des), 1), modes

    def initial_state_box(self):
        cfg = self.settings
        return np.array([cfg.initial_gap[0], 0.0, 0.0, 0.0]), np.array([cfg.initial_gap[1], cfg.max_speed, 0.0, cfg.max_speed])

    def parameter_box(self):
        v = self.settings.max_speed
        return np.array([0.0, 0.0]), np.array([v, v])

    def sample_initial_states(self, rng: np.random.Generator, batch: int, theta: np.ndarray | None = None) -> np.ndarray:
        """Initial states ``(B, 4)``; their speeds follow ``theta`` (sampled if not given)."""
        cfg = self.settings
        if theta is None:
            theta, _ = self.sample_parameters(rng, batch)
        x = np.zeros((batch, 4))
        x[:, 0] = rng.uniform(*cfg.initial_gap, batch)
        x[:, 1] = theta[:, 0]
        x[:, 3] = np.clip(theta[:, 1] + cfg.initial_speed_noise * rng.standard_normal(batch), 0.0, cfg.max_speed)
        return x
