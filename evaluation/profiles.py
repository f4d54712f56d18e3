"""Evaluation profiles: named sets of the settings that decide how a study evaluates agents.

A profile configures the three things a trial is made of, explicitly and without globals:

- the scenario (``profile.scenario(name)``: ``make_scenario(name, **profile.scenario_kwargs(name))``,
  e.g. the intersection's road width), and the scenario the shipped VAE checkpoint was trained
  for (``profile.model_scenario(scenario)``: agents load their model for that one, so a model
  trained at one road width can be evaluated at another);
- the environment (``profile.env_kwargs()``: how the simulated human acts when its game solve
  fails, and how the receding-horizon warm start of its solve is made);
- the agents (``profile.agent_kwargs(scenario)``: ``{"settings": PlannerSettings(...)}`` for the
  game-theoretic planners, the robot's fallbacks, the warm starts, the checkpoint and the MLE
  variant (``agents.PlannerSettings``); ``{}`` for the default profile, so agents are made exactly
  as without profiles).

The environment and the agents know nothing of profiles: they take explicit settings, and this
module turns a profile into them.

``PROFILES`` holds the registered ones, ``get_profile(name)`` looks one up:

- ``default``: the project's own evaluation (the behaviour without a profile, bit for bit).
- ``original``: the evaluation script of the paper's public Julia code, as far as that code
  tells (see ``ORIGINAL``'s docstring and the README section "Evaluation profiles").

Profiles are frozen dataclasses of plain values: ``to_dict()`` / ``EvalProfile.from_dict()``
round-trip them through JSON. A run folder stores the profile's name (``config.json``).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

from bayes_inverse.agents.settings import PlannerSettings
from bayes_inverse.envs.core import HUMAN_ON_FAILURE
from bayes_inverse.envs.scenarios import make_scenario
from bayes_inverse.envs.scenarios.base import Scenario, jsonable


@dataclass(frozen=True)
class EvalProfile:
    """Settings of an evaluation; the defaults are the project's own evaluation.

    Attributes:
        name: registry name.
        description: one line for people.
        scenarios: the scenarios the profile applies to (``None``: all).
        road_width: the intersection's road width at evaluation (``None``: the scenario's
            default, 0.6). Sets the lanes, the human-goal prior, the robot's start and goal,
            and the box of hidden parameters (MLE clamp box and R-MLE initial guesses).
        model_road_width: road width of the scenario the agents' VAE checkpoint was trained
            for (``None``: the evaluated scenario itself).
        model_checkpoint: the shipped checkpoint the agents' VAE is loaded from
            (``inference.load_pretrained``), ``{scenario}`` standing for the evaluated
            scenario's name (``None``: the scenario's own, ``"{scenario}"``).
        model_checkpoints: per-scenario exceptions to ``model_checkpoint``,
            ``((scenario, checkpoint name), ...)`` (sorted by scenario): the evaluated scenario
            named here loads that checkpoint instead. Every scenario named must be one the
            profile applies to.
        human_on_failure: what the simulated human does when its game solve fails (after the
            solver's cold retries): ``"brake"`` (decelerate toward standstill, no steering) or
            ``"unconverged_plan"`` (the first control of the unconverged plan, clipped to the
            control bounds; a non-finite plan still brakes).
        gt_on_failure: what the robot does when the ground-truth plan it follows fails (GT at
            every step; the other planners in the first window, where they follow GT; B-PinE
            in the first window, where it plans against its prior belief): ``"brake"`` (the
            robot's ``robot_on_failure``) or ``"unconverged_plan"``.
        robot_on_failure: the robot's brake when a plan from an estimate fails:
            ``"brake"`` (decelerate toward standstill) or ``"max_deceleration"`` (full
            deceleration against the velocity, which reverses a standing vehicle).
        warm_start_shift: receding-horizon warm starts of the game solves (the human's, the
            robot's plans, the MLE's from one call to the next): the previous solution
            advanced by this many stages (1) or reused as it is (0).
        mle: overrides of ``inference.mle.MLEConfig`` for the MLE agents, ``((name, value), ...)``.
        mle_solver: overrides of the MLE's inner solver options (``inference.mle.DEFAULT_SOLVER``).
        mle_prediction_horizon: the MLE's prediction game horizon (``None``: the VAE's, as
            without a profile; 0: the bare game). Agents given one explicitly keep theirs.
    """

    name: str
    description: str = ""
    scenarios: tuple[str, ...] | None = None
    road_width: float | None = None
    model_road_width: float | None = None
    human_on_failure: str = "brake"
    gt_on_failure: str = "brake"
    robot_on_failure: str = "brake"
    warm_start_shift: int = 1
    mle: tuple = ()
    mle_solver: tuple = ()
    mle_prediction_horizon: int | None = None
    model_checkpoint: str | None = None
    model_checkpoints: tuple = ()

    def __post_init__(self):
        if self.human_on_failure not in HUMAN_ON_FAILURE:
            raise ValueError(f"profile {self.name!r}: human_on_failure must be one of {HUMAN_ON_FAILURE}, "
                             f"got {self.human_on_failure!r}")
        try:  # the planners' part is checked (and its pairs normalized) where it is defined
            planner = PlannerSettings(gt_on_failure=self.gt_on_failure, robot_on_failure=self.robot_on_failure,
                                      warm_start_shift=self.warm_start_shift, mle=self.mle, mle_solver=self.mle_solver)
        except ValueError as e:
            raise ValueError(f"profile {self.name!r}: {e}") from None
        for field in ("road_width", "model_road_width"):
            v = getattr(self, field)
            if v is not None and not v > 0:
                raise ValueError(f"profile {self.name!r}: {field} must be positive, got {v!r}")
        if self.model_checkpoint is not None:
            try:
                ok = isinstance(self.model_checkpoint, str) and bool(self.model_checkpoint.format(scenario="x"))
            except (KeyError, IndexError, ValueError):
                ok = False
            if not ok:
                raise ValueError(f"profile {self.name!r}: model_checkpoint must be a checkpoint name in which only "
                                 f"'{{scenario}}' is replaced, got {self.model_checkpoint!r}")
        object.__setattr__(self, "model_checkpoints", self._checkpoint_pairs())
        # tuples of pairs, whatever JSON or the caller gave
        object.__setattr__(self, "mle", planner.mle)
        object.__setattr__(self, "mle_solver", planner.mle_solver)
        if self.scenarios is not None:
            object.__setattr__(self, "scenarios", tuple(self.scenarios))

    def _checkpoint_pairs(self) -> tuple:
        """``model_checkpoints`` checked, as a tuple of ``(scenario, name)`` tuples sorted by scenario."""
        given = self.model_checkpoints
        pair = lambda p: isinstance(p, (list, tuple)) and len(p) == 2 and all(isinstance(x, str) and x for x in p)  # noqa: E731
        if isinstance(given, (str, dict)) or not isinstance(given, (list, tuple)) or not all(pair(p) for p in given):
            raise ValueError(f"profile {self.name!r}: model_checkpoints must be a sequence of (scenario, checkpoint name) "
                             f"pairs of non-empty strings, got {given!r}")
        pairs = tuple(sorted((k, v) for k, v in given))
        if len({k for k, _ in pairs}) != len(pairs):
            raise ValueError(f"profile {self.name!r}: model_checkpoints names a scenario twice: {given!r}")
        outside = [k for k, _ in pairs if self.scenarios is not None and k not in self.scenarios]
        if outside:
            raise ValueError(f"profile {self.name!r}: model_checkpoints names scenarios {outside} the profile does not "
                             f"apply to ({list(self.scenarios)})")
        return pairs

    # -- what it configures ----------------------------------------------------------------
    def check_scenario(self, name: str) -> None:
        """``ValueError`` unless the profile applies to scenario ``name``."""
        if self.scenarios is not None and name not in self.scenarios:
            raise ValueError(f"profile {self.name!r} applies to the scenarios {list(self.scenarios)}, not {name!r}")

    def scenario_kwargs(self, name: str) -> dict:
        """Keyword arguments of ``make_scenario(name, ...)`` for the evaluated scenario."""
        self.check_scenario(name)
        return {"road_width": self.road_width} if self.road_width is not None else {}

    def scenario(self, name: str) -> Scenario:
        """The evaluated scenario ``name``, configured."""
        return make_scenario(name, **self.scenario_kwargs(name))

    def model_scenario(self, scenario: Scenario) -> Scenario:
        """The scenario the agents' VAE checkpoint was trained for, given the evaluated one
        (the evaluated one itself unless ``model_road_width`` says otherwise)."""
        if self.model_road_width is None:
            return scenario
        return make_scenario(scenario.name, road_width=self.model_road_width)

    def model_name(self, scenario: Scenario) -> str:
        """The name of the shipped checkpoint the agents load for the evaluated ``scenario``."""
        own = dict(self.model_checkpoints).get(scenario.name)
        if own is not None:
            return own
        return scenario.name if self.model_checkpoint is None else self.model_checkpoint.format(scenario=scenario.name)

    def env_kwargs(self) -> dict:
        """Keyword arguments of ``BayesInverseVectorEnv`` / ``BatchedSimulation``."""
        return {"human_on_failure": self.human_on_failure, "warm_start_shift": self.warm_start_shift}

    @property
    def is_default(self) -> bool:
        """Whether the profile's settings are the project's defaults (its name aside)."""
        return _settings(self) == _settings(DEFAULT)

    def planner_settings(self, scenario: str) -> PlannerSettings:
        """The planners' settings (``agents.PlannerSettings``) for the evaluated scenario ``scenario``."""
        sc = self.scenario(scenario)
        return PlannerSettings(
            model=self.model_name(sc),
            model_scenario=(("road_width", self.model_road_width),) if self.model_road_width is not None else (),
            gt_on_failure=self.gt_on_failure, robot_on_failure=self.robot_on_failure,
            warm_start_shift=self.warm_start_shift, mle=self.mle, mle_solver=self.mle_solver,
            mle_prediction_horizon=self.mle_prediction_horizon)

    def agent_kwargs(self, scenario: str) -> dict:
        """Keyword arguments of ``agents.make`` for the evaluated scenario ``scenario``:
        ``{"settings": planner_settings(scenario)}``, or ``{}`` for default settings (agents, plugins
        included, are made exactly as without profiles)."""
        return {} if self.is_default else {"settings": self.planner_settings(scenario)}

    # -- JSON ------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return jsonable(self)

    @staticmethod
    def from_dict(d: dict) -> EvalProfile:
        fields = {f.name for f in dataclasses.fields(EvalProfile)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"unknown profile entries {unknown}")
        return EvalProfile(**d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def _settings(p: EvalProfile) -> dict:
    d = p.to_dict()
    d.pop("name")
    d.pop("description")
    return d


DEFAULT = EvalProfile("default", "the project's own evaluation")

ORIGINAL = EvalProfile(
    "original",
    "the evaluation script of the paper's public Julia code (intersection_inference.jl, mle.jl)",
    scenarios=("intersection",),
    road_width=0.45,
    model_road_width=0.6,
    human_on_failure="unconverged_plan",
    gt_on_failure="unconverged_plan",
    robot_on_failure="max_deceleration",
    warm_start_shift=0,
    mle=(
        ("method", "gradient"),
        ("observe", "positions_headings"),
        ("clamp", "before_step"),
        ("start_state_lr", 1e-3),
        ("start_state_clip", 10.0),
        ("stop_below", 1e-4),
        ("max_failed_solves", 4),
        ("unconverged_gradients", True),
        ("step_known", True),
    ),
    mle_solver=(("tol", 1e-6), ("max_iter", 25), ("retry", True)),
    mle_prediction_horizon=0,
)
"""The ``original`` profile: the evaluation of the paper's public Julia code
(``xinjie-liu/AutoEncodingBayesianInverseGames.jl``, commit 890218e), as far as that code tells.
Whether the paper's 1500-trial numbers were produced with these defaults is not stated there.
Intersection only (the only scenario of that code).

Reproduced:

- road width 0.45 at evaluation (``intersection_inference.jl``: ``lw = 0.45``), with the VAE
  trained at 0.6 used unchanged (the checkpoint of the 0.6 scenario, decoder box included);
- the human follows its unconverged plan when its solve (warm, then cold) fails
  (``solve_game_with_resolve!`` in ``general_utils.jl``), and so does the robot while it
  follows the GT joint plan (the same solve there) or B-PinE's prior-belief plan (the first
  window, where the script applies the plan whatever its status);
- the robot's emergency brake is full deceleration against its velocity
  (``create_dummy_strategy(..., "max_acceleration")``);
- warm starts are the previous solutions as they are, unshifted (``solve.jl``; on the
  intersection this about doubles the interior-point iterations of the closed loop);
- the MLE (``mle.jl``): the bare T = 15 game; both players' ``(px, py, th)`` observed; the
  human's window-start state estimated too (step 1e-3, gradient clipped to +-10, the robot's
  state masked, kept only within one call); stopping when both updates' norms are < 1e-4 or
  after 4 failed inner solves in a row; inner solves to 1e-6 with cold retries, and their
  gradient used even when they did not converge; the estimate clamped before each gradient
  step and returned unclamped; the gradient step taken on the whole goal vector, so the
  robot plans with its own goal moved by the last step (the script resets it only before
  each step).

Not reproduced (see the README table): PATH itself (its unconverged outputs and tolerances:
ours is an interior-point solver, whose unconverged iterate is what "unconverged" means
here); ForwardDiff's derivative masking near bounds (entries within 1e-3 of a bound get
zero derivative there; ours are the barrier-smoothed implicit derivatives); the heuristic
prior belief (``prior_belief_from_vae``: thresholds on decoder samples, used for B-PinE's first
window and the BP-MLE and St-BP guesses; ours clusters or samples the learned prior); the
random streams (one MersenneTwister(26) for all trials there, one seed per trial here).
"""

BOUNDED_VAE = EvalProfile(
    "bounded-vae",
    "the default evaluation, its VAE agents with the checkpoint trained with a bound on the decoder's "
    "pre-tanh outputs (VAEConfig.preactivation_bound = 2)",
    scenarios=("intersection",),
    model_checkpoint="{scenario}_bounded",
)
"""The ``bounded-vae`` profile: the ``default`` evaluation, except that B-PinE, B-MAP, St-BP,
BP-MLE (and every agent that loads the shipped VAE) load ``intersection_bounded``, trained with
``--preactivation-bound 2``; its posteriors are closer to the reference posterior (the models
table of ``docs/inference.md``). The paper's agents keep the plain checkpoint unless this
profile is asked for."""

EMPIRICAL_BAYES = EvalProfile(
    "empirical-bayes",
    "the default evaluation, its VAE agents with the empirical-Bayes checkpoint (a mixture prior fitted to the "
    "windows' marginal likelihood, likelihood variance 0.1)",
    scenarios=("highway", "intersection"),
    model_checkpoint="{scenario}_eb",
)
"""The ``empirical-bayes`` profile: the ``default`` evaluation, except that every agent that
loads the shipped VAE loads ``<scenario>_eb``: a mixture prior fitted by the empirical-Bayes fit
(``inference/empirical_bayes``) with the encoder trained against it, open-loop observation model
(``highway_eb``, ``intersection_eb``; the models table of ``docs/inference.md``; the closed-loop
models of ``closed-loop-eb`` fit the data better). The paper's agents keep the plain checkpoints
unless this profile is asked for."""

CLOSED_LOOP_EB = EvalProfile(
    "closed-loop-eb",
    "the default evaluation, its VAE agents with the closed-loop empirical-Bayes checkpoint (the windows predicted "
    "by the scenario's own receding-horizon play, a mixture prior fitted to them, a forward-KL encoder)",
    scenarios=("highway", "intersection", "intersection4"),
    model_checkpoint="{scenario}_eb_closed_loop",
    model_checkpoints=(("intersection", "intersection_eb_closed_loop_from_box"),),
)
"""The ``closed-loop-eb`` profile: the ``default`` evaluation, except that every agent that
loads the shipped VAE loads the scenario's closed-loop empirical-Bayes model:
``highway_eb_closed_loop``, ``intersection_eb_closed_loop_from_box`` and
``intersection4_eb_closed_loop``. Its observation model replays the scenario's re-planning over
the window (``VAEConfig.prediction = "closed_loop"``, the 4-player one's
``"closed_loop_braking"``), its prior is fitted by the empirical-Bayes fit and its encoder by the
sleep phase of ``forward_kl`` (the highway's also sees each window's start state,
``VAEConfig.encoder_context``). The 2-player intersection's is made from its dataset alone in
about an hour (``recipes/closed_loop_model_from_scratch.sh``); the 4-player one is round 7 of a
closed-loop chain (``recipes/closed_loop_eb_round.sh``). How close each comes to the inference
targets: the models table of ``docs/inference.md``. The agents' run time is that of any VAE: the
closed loop is only in training."""

PROFILES: dict[str, EvalProfile] = {p.name: p for p in (DEFAULT, ORIGINAL, BOUNDED_VAE, EMPIRICAL_BAYES, CLOSED_LOOP_EB)}


def get_profile(name: str | EvalProfile) -> EvalProfile:
    """The registered profile ``name`` (a profile is returned as it is)."""
    if isinstance(name, EvalProfile):
        return name
    try:
        return PROFILES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown profile {name!r}; profiles are {sorted(PROFILES)}") from None
