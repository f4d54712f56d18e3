"""Intersection geometry and games: the paper's 2-player game with the reference numbers, and
the pieces the 4-player variant reuses (rotated copies of the reference human).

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
import torch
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
    speed_limit: float = 0.2  #: bound on ``|v|`` [units/s]
    accel_limit: float = 0.12  #: bound on ``|a|`` [units/s^2]
    steer_limit: float = math.pi / 4  #: bound on ``|phi|`` [rad]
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


def rotate(v, quarter_turns: int) -> tuple[float, float]:
    """Rotate a 2-vector counterclockwise by ``quarter_turns * 90`` degrees (exactly)."""
    x, y = v
    for _ in range(quarter_turns % 4):
        x, y = -y, x
    return (x, y)


@dataclass(frozen=True)
class Approach:
    """A human approaching the intersection: the reference human (from the north, turning left
    or going straight) rotated counterclockwise by ``quarter_turns`` quarter turns. From the
    north: 0; from the west: 1; from the south: 2; from the east: 3."""

    name: str
    quarter_turns: int

    def initial_state(self, g: IntersectionGeometry) -> tuple[float, float, float, float]:
        """Reference human start ``(-r, ll/2.5, 0, -pi/2)``, rotated."""
        px, py = rotate((-g.vehicle_radius, g.road_length / 2.5), self.quarter_turns)
        return (px, py, 0.0, -math.pi / 2 + self.quarter_turns * math.pi / 2)

    def lane_union(self, g: IntersectionGeometry, body: int, sharpness: float) -> SmoothMax:
        """In the incoming lane or in the lane after a left turn (walls shifted in by ``r``)."""
        r = g.vehicle_radius
        normals = tuple(rotate(a, self.quarter_turns) for a in ((-1.0, 0.0), (0.0, -1.0)))
        return SmoothMax(vars=xs(body, 0, 1), A=normals, b=(-r, -r), sharpness=sharpness)

    def goal_modes(self, g: IntersectionGeometry) -> dict[str, tuple[tuple[float, float], tuple[float, float]]]:
        """Mean and standard deviation of the goal per mode (the reference values, rotated)."""
        h = g.lane_width
        s_long, s_lat = h / 16, (h - 2 * g.vehicle_radius) / 6
        swap = self.quarter_turns % 2 == 1
        modes = {"left": ((1.5 * h, -0.5 * h), (s_long, s_lat)), "straight": ((-0.5 * h, -1.5 * h), (s_lat, s_long))}
        return {k: (rotate(m, self.quarter_turns), (s[1], s[0]) if swap else s) for k, (m, s) in modes.items()}

    def goal_box(self, g: IntersectionGeometry) -> tuple[tuple[float, float], tuple[float, float]]:
        """``(low, high)`` corners of the region the goal lives in: the reference decoder box
        ``x in [-(lw/2 - r), lw]``, ``y in [-lw, -r]``, rotated."""
        lo, hi = (-(g.lane_width - g.vehicle_radius), -g.road_width), (g.road_width, -g.vehicle_radius)
        corners = [rotate(c, self.quarter_turns) for c in (lo, hi)]
        return (tuple(min(c[i] for c in corners) for i in (0, 1)), tuple(max(c[i] for c in corners) for i in (0, 1)))

    def clamp_goal(self, goal, g: IntersectionGeometry):
        """The reference clamps samples to ``x >= -(lw/2 - r)``, ``y <= -r`` (rotated here)."""
        lo, hi = self.goal_box(g)
        return np.clip(goal, lo, hi)


FROM_NORTH = Approach("from_north", 0)


def robot_lane(g: IntersectionGeometry, body: int = 0):
    """Northbound lane ``r <= px <= lw/2 - r``."""
    return box(xs(body, 0)[0], g.vehicle_radius, g.lane_width - g.vehicle_radius)


def robot_start_y_range(g: IntersectionGeometry) -> tuple[float, float]:
    """Robot start ``py ~ U(-ll/1.94, -ll/2.55)`` (reference)."""
    return (-g.road_length / 1.94, -g.road_length / 2.55)


def robot_goal(g: IntersectionGeometry) -> tuple[float, float]:
    return (g.road_width / 4, g.road_length / 4)


def make_intersection_game(cfg: IntersectionGameConfig = IntersectionGameConfig()) -> TrajectoryGame:
    g = cfg.geometry
    robot = PlayerSpec("robot", bicycle(cfg), player_costs(cfg, 0, (1,), (0, 1)), (robot_lane(g),))
    human = PlayerSpec("human", bicycle(cfg), player_costs(cfg, 1, (0,), (2, 3)), (FROM_NORTH.lane_union(g, 1, cfg.union_sharpness),))
    return TrajectoryGame.from_players(cfg.horizon, (robot, human), PARAMETERS)


class IntersectionEpisodes:
    """Contact, goal and reset boxes of the intersection scenarios (mixed into their
    ``Scenario`` classes, which name their humans' ``approaches``).

    Contact: the robot's centre within one vehicle radius ``r`` of another vehicle's (the
    study's ``d < r``). Not ``d < 2r``: the collision cost is a soft hinge, and GT's own closed
    loop passes a left-turning human at a median 0.13 < 2r = 0.16, so disc overlap would flag
    nearly every left-turn episode. Goal: the robot's position within ``GOAL_TOLERANCE_RADII``
    vehicle radii of its goal (``robot.goal``) at the episode's end: GT's own closed loop ends
    a median 0.078 from it and at most 0.198 (200 episodes of the 2-player intersection,
    ``research/gt_contact.py``), within 3 radii (0.24); the robot starts about 1.3 from it."""

    #: ``goal_tolerance`` in vehicle radii
    GOAL_TOLERANCE_RADII = 3.0
    #: the humans' approaches, in player order (set by each scenario)
    approaches: tuple = ()

    def initial_state_box(self):
        """The robot anywhere on its start segment, the humans at their approaches' starts."""
        g = self.settings.game.geometry
        lo, hi = robot_start_y_range(g)
        humans = np.concatenate([np.asarray(a.initial_state(g), dtype=np.float64) for a in self.approaches])
        return (np.concatenate([[g.road_width / 4, lo, 0.0, np.pi / 2], humans]),
                np.concatenate([[g.road_width / 4, hi, 0.0, np.pi / 2], humans]))

    def parameter_box(self):
        """The robot's goal anywhere on the road (the scenario's is ``robot_goal``), the humans'
        within their goal boxes."""
        half = self.settings.game.geometry.road_length / 2
        return np.concatenate([[-half, -half], self.hidden_low]), np.concatenate([[half, half], self.hidden_high])

    def admissible_states(self, states, observer: int, margin: float = 0.005):
        """``Scenario.admissible_states``, and each human other than ``observer`` inside its lane
        union (``Approach.lane_union``: its incoming lane or the lane after its left turn, walls
        shifted in by ``r``): a position that violates the game's smooth union constraint is
        moved along the normal of the nearer wall to ``margin`` inside it (the nearest point of the
        union with that margin). A standing human observed across its wall would make the game
        infeasible: it cannot move back within one step. Positions the constraint admits stay."""
        out = super().admissible_states(states, observer, margin)
        cfg = self.settings.game
        for k, approach in enumerate(self.approaches):
            player = k + 1
            if player == observer:
                continue
            o = self.game.structure.xoff[player]
            p = out[:, o:o + 2]
            union = approach.lane_union(cfg.geometry, player, cfg.union_sharpness)  # the game's own constraint
            outside = union.evaluate(p, None)[0][:, 0] < 0
            A = torch.tensor(union.A, dtype=p.dtype, device=p.device)
            need = margin - (p @ A.T + torch.tensor(union.b, dtype=p.dtype, device=p.device))  # to each wall's half-plane
            j = need.argmin(-1)
            step = need.gather(1, j[:, None]) * A[j]
            out[:, o:o + 2] = torch.where(outside[:, None], p + step, p)
        return out

    def _set_episodes(self, g: IntersectionGeometry) -> None:
        self.contact_distance = float(g.vehicle_radius)
        self.contact_definition = (f"the robot's centre within one vehicle radius (r = {g.vehicle_radius:g}) "
                                   f"of another vehicle's")
        self.goal_tolerance = self.GOAL_TOLERANCE_RADII * float(g.vehicle_radius)

    def goal_position(self, theta):
        return self.param(theta, "robot.goal")
