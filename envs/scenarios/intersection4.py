"""The 4-player intersection: the robot and three humans from the other three directions.

Geometry, dynamics, costs and limits are those of the 2-player intersection (right-hand
traffic, lanes ``lw / 2`` wide, kinematic bicycles, goal tracking + control effort + a
collision hinge against every other vehicle). The robot (player 0) drives north to
``(lw/4, ll/4)`` as in the 2-player game. The humans are the reference human rotated to each
approach (``Approach`` in ``intersection_game.py``):

- ``human_n`` (player 1) from the north: straight south, or left (east);
- ``human_w`` (player 2) from the west: straight east, or left (north, behind the robot);
- ``human_e`` (player 3) from the east: straight west, or left (south).

Each human's hidden goal has the reference two-mode prior (left turn or straight, equal
weights, the reference standard deviations, rotated with the approach) and the reference box,
rotated; the three humans' modes are independent. Each human stays in the union of its
incoming lane and the lane after a left turn (log-sum-exp, sharpness 5). Initial states: the
robot as in the 2-player scenario; every human at the reference human's start, rotated.
The paper shows this scenario only qualitatively; all choices here are ours.

Observations per step: the robot's ``py`` and every human's ``(px, py, th)``; window 15;
episodes of 75 transitions. Mode labels: an integer in ``0..7`` whose bit ``k`` is 1 if human
``k`` goes straight (0: all turn left).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from bayes_inverse.solver import ParameterLayout, PlayerSpec, TrajectoryGame

from .base import ObservedComponent, Scenario
from .intersection_game import (
    Approach,
    IntersectionEpisodes,
    IntersectionGameConfig,
    bicycle,
    player_costs,
    robot_goal,
    robot_lane,
    robot_start_y_range,
)

APPROACHES = (Approach("human_n", 0), Approach("human_w", 1), Approach("human_e", 3))


@dataclass(frozen=True)
class Intersection4Config:
    game: IntersectionGameConfig = field(default_factory=IntersectionGameConfig)
    episode_steps: int = 75
    window: int = 15


def make_intersection4_game(cfg: IntersectionGameConfig = IntersectionGameConfig()) -> TrajectoryGame:
    g = cfg.geometry
    layout = ParameterLayout.of(("goal", 2, "robot"), *((("goal", 2, a.name)) for a in APPROACHES))
    everyone = range(1 + len(APPROACHES))
    players = [PlayerSpec("robot", bicycle(cfg), player_costs(cfg, 0, tuple(j for j in everyone if j), (0, 1)), (robot_lane(g),))]
    for k, a in enumerate(APPROACHES, start=1):
        others = tuple(j for j in everyone if j != k)
        players.append(PlayerSpec(a.name, bicycle(cfg), player_costs(cfg, k, others, (2 * k, 2 * k + 1)),
                                  (a.lane_union(g, k, cfg.union_sharpness),)))
    return TrajectoryGame.from_players(cfg.horizon, tuple(players), layout)


class Intersection4Scenario(IntersectionEpisodes, Scenario):
    name = "intersection4"
    env_name = "Intersection4"  #: Gymnasium id ``BayesInverse/Intersection4-v<version>``
    approaches = APPROACHES
    #: dataset episodes (all, for training) of ``generate_dataset`` and the dataset CLI
    dataset_episodes = (150, 120)
    #: ``VAEConfig`` entries other than its defaults (20-step 4-player games are much harder to solve cold (``docs/benchmarks.md``): the 15-step default)
    vae_defaults = {}

    study_figures = ("belief_evolution",)

    def draw(self, ax, states, theta, overlays):
        from ..rendering import draw_intersection

        draw_intersection(ax, self, states, theta, overlays)
    mode_names = tuple(
        "/".join("straight" if (m >> k) & 1 else "left" for k in range(len(APPROACHES))) for m in range(2 ** len(APPROACHES))
    )

    def __init__(self, config: Intersection4Config | None = None):
        self.settings = config or Intersection4Config()
        g = self.settings.game.geometry
        self.game = make_intersection4_game(self.settings.game)
        self.robot = 0
        self.player_names = ("robot",) + tuple(a.name for a in APPROACHES)
        self.hidden_keys = tuple(f"{a.name}.goal" for a in APPROACHES)
        boxes = [a.goal_box(g) for a in APPROACHES]
        self.hidden_low = np.concatenate([b[0] for b in boxes])
        self.hidden_high = np.concatenate([b[1] for b in boxes])
        self.episode_steps = self.settings.episode_steps
        self.window = self.settings.window
        self._set_episodes(g)
        obs = [ObservedComponent(0, 1, "robot.py")]
        for k, a in enumerate(APPROACHES, start=1):
            obs += [ObservedComponent(k, 0, f"{a.name}.px"), ObservedComponent(k, 1, f"{a.name}.py"),
                    ObservedComponent(k, 3, f"{a.name}.th")]
        self.observed = tuple(obs)

    def sample_initial_states(self, rng: np.random.Generator, batch: int, theta: np.ndarray | None = None) -> np.ndarray:
        g = self.settings.game.geometry
        lo, hi = robot_start_y_range(g)
        x = np.zeros((batch, 4 * (1 + len(APPROACHES))))
        x[:, 0] = g.road_width / 4
        x[:, 1] = rng.uniform(lo, hi, batch)
        x[:, 3] = np.pi / 2
        for k, a in enumerate(APPROACHES, start=1):
            x[:, 4 * k : 4 * k + 4] = a.initial_state(g)
        return x


    def sample_parameters(self, rng: np.random.Generator, batch: int, modes: np.ndarray | None = None):
        g = self.settings.game.geometry
        if modes is None:
            modes = rng.integers(0, 2 ** len(APPROACHES), batch)
        theta = [np.tile(robot_goal(g), (batch, 1))]
        for k, a in enumerate(APPROACHES):
            straight = (modes >> k) & 1
            table = a.goal_modes(g)
            mean = np.where(straight[:, None] == 1, table["straight"][0], table["left"][0])
            std = np.where(straight[:, None] == 1, table["straight"][1], table["left"][1])
            theta.append(a.clamp_goal(mean + std * rng.standard_normal((batch, 2)), g))
        return np.concatenate(theta, 1), modes
