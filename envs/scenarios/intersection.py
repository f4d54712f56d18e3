"""The 2-player intersection: the paper's planning experiment, with the reference numbers.

The robot (player 0) drives north and wants to reach ``(lw/4, ll/4)``; the human (player 1)
comes from the north and either turns left (east) or goes straight (south). The human's goal
is hidden from the robot; its prior is the equal-weight mixture of two diagonal Gaussians

    left:      mean (0.45, -0.15), std (0.0188, 0.0233)
    straight:  mean (-0.15, -0.45), std (0.0233, 0.0188)

with samples clamped to the box ``x in [-(lw/2 - r), lw]``, ``y in [-lw, -r]`` (where decoders
and estimators stay too). Initial states: robot ``(lw/4, U(-ll/1.94, -ll/2.55), 0, pi/2)``,
human ``(-r, ll/2.5, 0, -pi/2)``. Episodes have 75 transitions (76 states). The robot observes,
per step, its own ``py`` and the human's ``(px, py, th)`` (the reference VAE's 4 features);
inference uses windows of 15 steps. Mode labels: 0 = left, 1 = straight.

The numbers above are those of road width ``lw = 0.6``; ``IntersectionScenario(road_width=w)``
(``make_scenario("intersection", road_width=0.45)``: the original code's evaluation, see
``profiles.py``) scales them as the reference's general forms do (``geometry`` and
``intersection_game.Approach``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from .base import ObservedComponent, Scenario
from .intersection_game import (
    FROM_NORTH,
    IntersectionEpisodes,
    IntersectionGameConfig,
    make_intersection_game,
    robot_goal,
    robot_start_y_range,
)


@dataclass(frozen=True)
class IntersectionConfig:
    game: IntersectionGameConfig = field(default_factory=IntersectionGameConfig)
    episode_steps: int = 75  #: transitions per episode
    window: int = 15  #: observation window of inference [steps]


class IntersectionScenario(IntersectionEpisodes, Scenario):
    name = "intersection"
    env_name = "Intersection"  #: Gymnasium id ``BayesInverse/Intersection-v<version>``
    approaches = (FROM_NORTH,)
    #: dataset episodes (all, for training) of ``generate_dataset`` and the dataset CLI
    dataset_episodes = (700, 560)
    #: ``VAEConfig`` entries other than its defaults (see ``inference/vae.py``)
    vae_defaults = {"prediction_horizon": 20}

    study_figures = ("qualitative", "mle_landscape")

    def trial_settings(self, gt_states, modes):
        """The paper's settings: ``"S3"`` the human goes straight; turning left, ``"S1"`` if it
        enters the robot's lane before the robot is past the turn (it goes first), else ``"S2"``."""
        import numpy as np

        r = self.settings.game.geometry.vehicle_radius
        gt_states, modes = np.asarray(gt_states), np.asarray(modes)
        human_in_robot_lane = _first_time(gt_states[:, :, 4] >= r)
        robot_past_turn = _first_time(gt_states[:, :, 1] >= -r)
        left = modes == self.mode_names.index("left")
        return np.where(~left, "S3", np.where(human_in_robot_lane < robot_past_turn, "S1", "S2"))

    def draw(self, ax, states, theta, overlays):
        from ..rendering import draw_intersection

        draw_intersection(ax, self, states, theta, overlays)
    mode_names = ("left", "straight")

    def __init__(self, config: IntersectionConfig | None = None, *, road_width: float | None = None):
        """``road_width`` (e.g. ``make_scenario("intersection", road_width=0.45)``) replaces the
        geometry's road width of ``config``; lanes, prior, start and goal states and the box
        of hidden parameters all follow from it."""
        config = config or IntersectionConfig()
        if road_width is not None:
            g = config.game.geometry
            if not road_width > 4 * g.vehicle_radius:
                raise ValueError(f"road_width must exceed 4 vehicle radii ({4 * g.vehicle_radius}) so that a vehicle "
                                 f"fits its lane, got {road_width!r}")
            geometry = dataclasses.replace(g, road_width=float(road_width))
            config = dataclasses.replace(config, game=dataclasses.replace(config.game, geometry=geometry))
        self.settings = config
        g = self.settings.game.geometry
        self.game = make_intersection_game(self.settings.game)
        self.robot = 0
        self.player_names = ("robot", "human")
        self.hidden_keys = ("human.goal",)
        lo, hi = FROM_NORTH.goal_box(g)
        self.hidden_low, self.hidden_high = np.array(lo), np.array(hi)
        self.episode_steps = self.settings.episode_steps
        self.window = self.settings.window
        self._set_episodes(g)
        self.observed = (
            ObservedComponent(0, 1, "robot.py"),
            ObservedComponent(1, 0, "human.px"),
            ObservedComponent(1, 1, "human.py"),
            ObservedComponent(1, 3, "human.th"),
        )

    def sample_initial_states(self, rng: np.random.Generator, batch: int, theta: np.ndarray | None = None) -> np.ndarray:
        g = self.settings.game.geometry
        lo, hi = robot_start_y_range(g)
        x = np.zeros((batch, 8))
        x[:, 0] = g.road_width / 4
        x[:, 1] = rng.uniform(lo, hi, batch)
        x[:, 3] = np.pi / 2
        x[:, 4:] = FROM_NORTH.initial_state(g)
        return x


    def sample_goals(self, rng: np.random.Generator, batch: int, modes: np.ndarray | None = None):
        """Human goals ``(B, 2)`` from the prior and their modes ``(B,)`` (0 left, 1 straight)."""
        g = self.settings.game.geometry
        table = FROM_NORTH.goal_modes(g)
        if modes is None:
            modes = (rng.random(batch) >= 0.5).astype(np.int64)
        mean = np.array([table[m][0] for m in self.mode_names])[modes]
        std = np.array([table[m][1] for m in self.mode_names])[modes]
        return FROM_NORTH.clamp_goal(mean + std * rng.standard_normal((batch, 2)), g), modes

    def sample_parameters(self, rng: np.random.Generator, batch: int, modes: np.ndarray | None = None):
        goal, modes = self.sample_goals(rng, batch, modes)
        theta = np.concatenate((np.tile(robot_goal(self.settings.game.geometry), (batch, 1)), goal), 1)
        return theta, modes


def _first_time(mask):
    """Index of the first True along the last axis (``inf`` if never)."""
    import numpy as np

    return np.where(mask.any(-1), mask.argmax(-1).astype(float), np.inf)
