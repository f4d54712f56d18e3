"""The planners' settings: what a study may change about how the game-theoretic planners act.

``PlannerSettings()`` is the project's own behaviour; the evaluation layer's profiles
(``bayes_inverse.evaluation.profiles``) turn a profile into one (``EvalProfile.agent_kwargs``), and
every planner takes it as ``settings=``. A plain frozen dataclass of JSON-like values.
"""
from __future__ import annotations

from dataclasses import dataclass

#: what the robot does when the ground-truth plan it follows fails (``PlannerSettings.gt_on_failure``)
GT_ON_FAILURE = ("brake", "unconverged_plan")
#: the robot's brake when a plan from an estimate fails (``PlannerSettings.robot_on_failure``)
ROBOT_ON_FAILURE = ("brake", "max_deceleration")
#: the state the planners' games start from (``PlannerSettings.start_state``)
START_STATES = ("observed", "admissible")


@dataclass(frozen=True)
class PlannerSettings:
    """How the planners act (the defaults: the project's own behaviour).

    Attributes:
        model: the shipped VAE checkpoint the VAE agents load (``inference.load_pretrained``;
            ``None``: the evaluated scenario's own, named like it).
        model_scenario: keyword arguments of ``make_scenario`` for the scenario that checkpoint was
            trained for, ``((name, value), ...)`` (empty: the evaluated scenario itself), so that a
            model trained at one road width plans in a scenario of another.
        gt_on_failure: what the robot does when the ground-truth plan it follows fails (GT at
            every step; the other planners in the first window, where they follow GT; B-PinE in
            the first window, where it plans against its prior belief): ``"brake"`` (the robot's
            ``robot_on_failure``) or ``"unconverged_plan"`` (the first control of the unconverged
            plan where it is finite).
        robot_on_failure: the robot's brake when a plan from an estimate fails: ``"brake"``
            (decelerate toward standstill) or ``"max_deceleration"`` (full deceleration against
            the velocity, which reverses a standing vehicle).
        warm_start_shift: receding-horizon warm starts of the robot's plans and the MLE's solves:
            the previous solution advanced by this many stages (1) or reused as it is (0).
        mle: overrides of ``inference.mle.MLEConfig`` for the MLE agents, ``((name, value), ...)``.
        mle_solver: overrides of the MLE's inner solver options (``inference.mle.DEFAULT_SOLVER``).
        mle_prediction_horizon: the MLE's prediction game horizon (``None``: the VAE's; 0: the bare
            game). Agents given one explicitly keep theirs.
        start_state: the state the robot's games start from: ``"observed"`` (the observation's
            ``state`` as it is, the paper's) or ``"admissible"`` (the other players moved to the
            nearest state the game admits, ``Scenario.admissible_states``: for noisy
            observations, where a state across a lane's wall makes the game infeasible).
    """

    model: str | None = None
    model_scenario: tuple = ()
    gt_on_failure: str = "brake"
    robot_on_failure: str = "brake"
    warm_start_shift: int = 1
    mle: tuple = ()
    mle_solver: tuple = ()
    mle_prediction_horizon: int | None = None
    start_state: str = "observed"

    def __post_init__(self):
        for field, allowed in (("gt_on_failure", GT_ON_FAILURE), ("robot_on_failure", ROBOT_ON_FAILURE),
                               ("start_state", START_STATES)):
            if getattr(self, field) not in allowed:
                raise ValueError(f"PlannerSettings.{field} must be one of {allowed}, got {getattr(self, field)!r}")
        if self.warm_start_shift not in (0, 1):
            raise ValueError(f"PlannerSettings.warm_start_shift must be 0 or 1, got {self.warm_start_shift!r}")
        if self.model is not None and (not isinstance(self.model, str) or not self.model):
            raise ValueError(f"PlannerSettings.model must be a checkpoint name or None, got {self.model!r}")
        for field in ("model_scenario", "mle", "mle_solver"):
            pairs = getattr(self, field)
            try:
                pairs = tuple((str(k), v) for k, v in pairs)
            except (TypeError, ValueError):
                raise ValueError(f"PlannerSettings.{field} must be a sequence of (name, value) pairs, got {pairs!r}") from None
            object.__setattr__(self, field, pairs)

    def model_name(self, scenario) -> str:
        """The shipped checkpoint the VAE agents load for ``scenario``."""
        return scenario.name if self.model is None else self.model

    def model_scenario_of(self, scenario):
        """The scenario the checkpoint was trained for, given the evaluated ``scenario``."""
        if not self.model_scenario:
            return scenario
        from bayes_inverse.envs.scenarios import make_scenario

        return make_scenario(scenario.name, **dict(self.model_scenario))

    def pretrained(self, scenario):
        """The shipped VAE these settings name for ``scenario``."""
        from bayes_inverse.inference import load_pretrained

        return load_pretrained(self.model_name(scenario), self.model_scenario_of(scenario))
