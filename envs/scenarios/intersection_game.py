"""The 2-player intersection game of the paper's main experiment, with the reference numbers.

Geometry in scaled units (not meters): road length ``ll = 2``, road width ``lw = 0.6`` (each
lane ``lw / 2``), vehicle collision radius ``r = 0.08``; the roads cross at the origin. The
robot (player 0) drives north in the lane ``0 < x < lw/2``; the human (player 1) comes from
the north in the lane ``-lw/2 < x < 0`` and either goes straight (south) or turns left (east,
into the lane ``-lw/2 < y < 0``).

Game (horizon ``T = 15``, ``dt = 0.1``), for player i with goal ``g_i`` (``theta`` layout
``robot.goal (2), human.goal (2)``)::

    J_i = sum_{t=0}^{T-1} ||p^i_{t+1} - g_i||^2 + 0.1 ||u^i_t||^2
                          + 400 max(0, 0.1825 - ||p^i_{t+1} - p^j_{t+1}||_eps)^3

with ``0.1825 = d_min + 0.0225``, ``d_min = 2 r`` and ``||x||_eps = sqrt(x'x + 1e-4)``, as in
the reference code. The paper writes the sum over t = 1..T-1; the reference code averages
over the horizon: both rescale every term of a player alike and have the same equilibria, so
we sum over all T stages. Kinematic bicycles (wheelbase 0.1) with ``v in [-0.2, 0.2]``,
``a in [-0.12, 0.12]``, ``phi in [-pi/4, pi/4]``; lane constraints on x_1..x_T with the walls
shifted inward by ``r``: robot ``r <= px <= lw/2 - r``; human
``smooth_max(-px - r, -py - r) >= 0`` (log-sum-exp, sharpness 5).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bayes_inverse.solver import (
    CollisionHinge,
    ControlEffort,
    KinematicBicycle,
    ParameterLayout,
    PlayerSpec,
    SmoothMax,
    TrajectoryGame,
    box,
    goal_tracking,
    xs,
)


@dataclass(frozen=True)
class IntersectionGeometry:
    """Road and vehicle sizes [scaled length units] and time step [s]."""

    road_length: float = 2.0
    road_width: float = 0.6
    vehicle_radius: float = 0.08
    dt: float = 0.1

    @property
    def lane_width(self) -> float:
        return self.road_width / 2


@dataclass(frozen=True)
class IntersectionGameConfig:
    """Cost weights and limits of the 2-player intersection game (reference values)."""

    geometry: IntersectionGeometry = IntersectionGeometry()
    horizon: int = 15
    wheelbase: float = 0.1
    speed_limit: float = 0.2  #: |v| bound [units/s]
    accel_limit: float = 0.12  #: |a| bound [units/s^2]
    steer_limit: float = math.pi / 4  #: |phi| bound [rad]
    goal_weight: float = 1.0
    control_weight: float = 0.1
    collision_weight: float = 400.0
    collision_margin: float = 0.0225  #: added to d_min = 2 r in the hinge
    distance_eps: float = 1e-4  #: smoothing of the distance, ||x||_eps = sqrt(x'x + eps)
    union_sharpness: float = 5.0

    @property
    def collision_distance(self) -> float:
        return 2 * self.geometry.vehicle_radius + self.collision_margin


def bicycle(cfg: IntersectionGameConfig) -> KinematicBicycle:
    inf = math.inf
    return KinematicBicycle(
        dt=cfg.geometry.dt,
        wheelbase=cfg.wheelbase,
        state_lower=(-inf, -inf, -cfg.speed_limit, -inf),
        state_upper=(inf, inf, cfg.speed_limit, inf),
        control_lower=(-cfg.accel_limit, -cfg.steer_limit),
        control_upper=(cfg.accel_limit, cfg.steer_limit),
    )


PARAMETERS = ParameterLayout.of(("goal", 2, "robot"), ("goal", 2, "human"))


def player_costs(cfg: IntersectionGameConfig, me: int, others: tuple[int, ...], goal: tuple[int, int]):
    """Goal tracking, control effort and collision hinges of the body ``me`` (shared by scenarios)."""
    costs = [
        goal_tracking(me, goal, weight=cfg.goal_weight),
        ControlEffort.of(me, 2, weight=cfg.control_weight),
    ]
    for j in others:
        costs.append(
            CollisionHinge(cfg.collision_weight, a=xs(me, 0, 1), b=xs(j, 0, 1),
                           distance=cfg.collision_distance, eps=cfg.distance_eps)
        )
    return tuple(costs)


def make_intersection_game(cfg: IntersectionGameConfig = IntersectionGameConfig()) -> TrajectoryGame:
    g = cfg.geometry
    r, half = g.vehicle_radius, g.lane_width
    robot_lane = box(xs(0, 0)[0], r, half - r)
    human_lane = SmoothMax(vars=xs(1, 0, 1), A=((-1.0, 0.0), (0.0, -1.0)), b=(-r, -r), sharpness=cfg.union_sharpness)
    robot = PlayerSpec("robot", bicycle(cfg), player_costs(cfg, 0, (1,), (0, 1)), (robot_lane,))
    human = PlayerSpec("human", bicycle(cfg), player_costs(cfg, 1, (0,), (2, 3)), (human_lane,))
    return TrajectoryGame.from_players(cfg.horizon, (robot, human), PARAMETERS)


# -- reference distributions -----------------------------------------------------------------
def robot_initial_y_range(g: IntersectionGeometry) -> tuple[float, float]:
    """Robot start ``py ~ U(-ll/1.94, -ll/2.55)`` (reference)."""
    return (-g.road_length / 1.94, -g.road_length / 2.55)


def sample_initial_states(rng: np.random.Generator, batch: int, cfg: IntersectionGameConfig = IntersectionGameConfig()) -> np.ndarray:
    """Joint initial states ``(B, 8)``: robot ``(lw/4, U(-ll/1.94, -ll/2.55), 0, pi/2)``,
    human ``(-r, ll/2.5, 0, -pi/2)``."""
    g = cfg.geometry
    lo, hi = robot_initial_y_range(g)
    x = np.zeros((batch, 8))
    x[:, 0] = g.road_width / 4
    x[:, 1] = rng.uniform(lo, hi, batch)
    x[:, 3] = math.pi / 2
    x[:, 4] = -g.vehicle_radius
    x[:, 5] = g.road_length / 2.5
    x[:, 7] = -math.pi / 2
    return x


def goal_modes(g: IntersectionGeometry) -> dict[str, tuple[tuple[float, float], tuple[float, float]]]:
    """Mean and standard deviation of the human's goal under each mode (reference values)."""
    h = g.lane_width
    s_long, s_lat = h / 16, (h - 2 * g.vehicle_radius) / 6
    return {
        "left": ((1.5 * h, -0.5 * h), (s_long, s_lat)),
        "straight": ((-0.5 * h, -1.5 * h), (s_lat, s_long)),
    }


def sample_human_goals(rng: np.random.Generator, batch: int, cfg: IntersectionGameConfig = IntersectionGameConfig(),
                       left: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Goals ``(B, 2)`` from the equal-weight two-mode mixture and the mode flags ``left (B,)``.

    Samples are clamped to ``x >= -(lw/2 - r)`` and ``y <= -r`` as in the reference.
    """
    g = cfg.geometry
    modes = goal_modes(g)
    if left is None:
        left = rng.random(batch) < 0.5
    mean = np.where(left[:, None], modes["left"][0], modes["straight"][0])
    std = np.where(left[:, None], modes["left"][1], modes["straight"][1])
    goal = mean + std * rng.standard_normal((batch, 2))
    goal[:, 0] = np.maximum(goal[:, 0], -(g.lane_width - g.vehicle_radius))
    goal[:, 1] = np.minimum(goal[:, 1], -g.vehicle_radius)
    return goal, left


def robot_goal(g: IntersectionGeometry) -> tuple[float, float]:
    return (g.road_width / 4, g.road_length / 4)


def sample_parameters(rng: np.random.Generator, batch: int, cfg: IntersectionGameConfig = IntersectionGameConfig()):
    """``theta (B, 4)`` = (robot goal, human goal) and the human's mode flags."""
    goal, left = sample_human_goals(rng, batch, cfg)
    theta = np.concatenate((np.tile(robot_goal(cfg.geometry), (batch, 1)), goal), 1)
    return theta, left
