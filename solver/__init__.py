"""Batched, differentiable open-loop generalized Nash game solver.

Layers: ``dynamics`` (batched models with closed-form derivatives), ``costs`` and
``constraints`` (stage terms), ``game`` (the ``TrajectoryGame`` description), ``assembly`` and
``newton`` (the linearized KKT conditions and their condensed Newton matrix), ``solve`` (the
interior-point solver), ``implicit`` (gradients by the implicit function theorem) and
``multi_hypothesis`` (the contingency game used to plan against a belief).
"""
from .autodiff import AutoConstraint, AutoCost, AutoDynamics, DerivativeCheck, check_derivatives
from .compiled import compiled_solves
from .constraints import ConstraintTerm, Linear, SmoothMax, box, half_plane
from .costs import (
    CollisionHinge,
    ControlEffort,
    CostTerm,
    GapHinge,
    RelativeTracking,
    Tracking,
    goal_tracking,
    speed_tracking,
)
from .dynamics import DoubleIntegrator, Dynamics, KinematicBicycle, LinearDynamics, ProductDynamics
from .game import Body, Player, PlayerSpec, SharedControls, TrajectoryGame
from .implicit import Tangents, solution_jacobian, solution_tangents
from .interior_point import constraint_values, player_costs, shift_warm_start, solve, stage_costs
from .parameters import ParameterBlock, ParameterLayout
from .result import Attempt, GameSolution, SolverOptions, Status, WarmStart
from .terms import Remap, Var, us, xs

__all__ = [
    "Attempt",
    "AutoConstraint",
    "AutoCost",
    "AutoDynamics",
    "Body",
    "CollisionHinge",
    "ConstraintTerm",
    "ControlEffort",
    "CostTerm",
    "DerivativeCheck",
    "DoubleIntegrator",
    "Dynamics",
    "GameSolution",
    "GapHinge",
    "KinematicBicycle",
    "Linear",
    "LinearDynamics",
    "ParameterBlock",
    "ParameterLayout",
    "Player",
    "PlayerSpec",
    "ProductDynamics",
    "RelativeTracking",
    "Remap",
    "SharedControls",
    "SmoothMax",
    "SolverOptions",
    "Status",
    "Tangents",
    "Tracking",
    "TrajectoryGame",
    "Var",
    "WarmStart",
    "box",
    "check_derivatives",
    "compiled_solves",
    "constraint_values",
    "goal_tracking",
    "half_plane",
    "player_costs",
    "shift_warm_start",
    "solution_jacobian",
    "solution_tangents",
    "solve",
    "speed_tracking",
    "stage_costs",
    "us",
    "xs",
]
from .multi_hypothesis import MultiHypothesisGame, multi_hypothesis_game

__all__ += ["MultiHypothesisGame", "multi_hypothesis_game"]
