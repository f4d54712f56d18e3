"""Game-playing traffic for highway-env: vehicles whose speed comes from the highway game.

highway-env builds its traffic from ``config["other_vehicles_type"]``, a class path (default
``highway_env.vehicle.behavior.IDMVehicle``; read by ``highway-v0``, ``merge-v0``,
``two-way-v0``, ``u-turn-v0`` and others). ``GameVehicle`` is a drop-in for it::

    import gymnasium as gym
    import bayes_inverse.envs.highway_traffic  # also registers highway-env's environments

    env = gym.make("highway-v0", config={
        "other_vehicles_type": "bayes_inverse.envs.highway_traffic.GameVehicle"})

Each such vehicle has a hidden desired speed drawn from the highway scenario's prior (a
mixture of two Gaussian modes) and chooses its acceleration by playing the project's 2-player
highway game (``envs/scenarios/highway.py``) with the vehicle it interacts with in its lane:

- with a vehicle ahead within ``INTERACTION_RANGE`` it is the game's rear player (it tracks its
  desired speed and keeps its gap); the vehicle ahead is the front player, assumed to hold its
  current speed (its reference speed);
- otherwise it is the front player, against the vehicle behind it (or against nobody: the
  front player's cost ignores the rear one, so it then simply tracks its desired speed).

While it changes lanes it plays one game per lane (its current and its target lane) and takes
the smaller acceleration, as highway-env's IDM does. Lateral control is highway-env's own:
MOBIL lane changes and its steering controller (``GameVehicleNoLaneChange``, or
``LANE_CHANGE = False`` in a subclass, keeps every vehicle in its lane).

Batching: the first ``act()`` of a simulation step solves the games of all game-playing
vehicles of the road in one batched solve (a per-road ``TrafficGames`` coordinator stored on
the road), warm-started from each vehicle's previous solution (shifted by the simulation step
when the game's stage length divides it). A row whose solve fails falls back to IDM for that
vehicle and step; the coordinator counts solves, decisions and fallbacks
(``traffic_statistics(road)``).

Units are highway-env's: positions in meters along the lane (its vehicles are 5 m long;
gaps are between centres), speeds in m/s, accelerations in m/s^2. highway-env calls the
other vehicles' ``act()`` at its *simulation* frequency (15 Hz by default; the ego acts at
the policy frequency), so the game vehicles re-plan at every simulation step and apply the
first stage of their plan until the next one (model-predictive game play). The game's own
stage length ``dt`` (0.2 s by default, horizon 15 stages = 3 s) is a planning resolution,
independent of the simulation step. The game's speed box is ``[0, max_speed]`` (40 m/s,
highway-env's ``Vehicle.MAX_SPEED``) and its acceleration box ``+-max_accel`` (6 m/s^2,
IDM's ``ACC_MAX``). Desired speeds are capped by the lane's speed limit as IDM caps its
target speed.

Configure by subclassing (highway-env takes a class path)::

    class CautiousTraffic(GameVehicle):
        GAME = dataclasses.replace(GameVehicle.GAME, safe_gap=30.0)
        FAST_PROBABILITY = 0.2

Needs the ``highway`` extra (``pip install 'bayes-inverse-games[highway]'``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

try:
    import highway_env  # noqa: F401  (importing it registers highway-env's environments)
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle
except ImportError as e:  # pragma: no cover - depends on the installation
    raise ImportError("game-playing highway-env traffic needs highway-env: "
                      "pip install 'bayes-inverse-games[highway]'") from e

from bayes_inverse.solver import SolverOptions, WarmStart, shift_warm_start, solve

from .scenarios.highway import HighwayConfig, HighwayScenario

#: the highway game in highway-env's units and speed range (see the module docstring)
TRAFFIC_GAME = HighwayConfig(dt=0.2, horizon=15, max_speed=40.0, max_accel=6.0, control_weight=0.1,
                             safe_gap=20.0, gap_weight=1.0, slow_mode=0.5, fast_mode=0.7, mode_std=1.0)

_ATTRIBUTE = "bayes_inverse_traffic"  # the road's attribute holding its coordinators


@dataclass
class TrafficStatistics:
    """Counters of one road's game-playing traffic."""

    solves: int = 0  #: batched solves (one per simulation step with game vehicles)
    games: int = 0  #: game instances solved (vehicles x lanes they consider)
    decisions: int = 0  #: vehicle-steps decided
    fallbacks: int = 0  #: vehicle-steps on which a game failed and IDM decided
    iterations: int = 0  #: Newton iterations over all games

    @property
    def fallback_rate(self) -> float:
        return self.fallbacks / max(self.decisions, 1)

    def __iadd__(self, other: TrafficStatistics) -> TrafficStatistics:
        for k in ("solves", "games", "decisions", "fallbacks", "iterations"):
            setattr(self, k, getattr(self, k) + getattr(other, k))
        return self


class TrafficGames:
    """The batched game solves of one road's game vehicles that share one game configuration."""

    def __init__(self, config: HighwayConfig, options: SolverOptions | None = None):
        self.config = config
        self.scenario = HighwayScenario(config)
        self.game = self.scenario.game
        self.options = options
        self.step = 0  #: simulation steps seen
        self.solved_step = -1  #: the step whose games were last solved
        self.sim_dt: float | None = None
        self.stats = TrafficStatistics()

    def advance(self, dt: float) -> None:
        """A simulation step of length ``dt`` [s] happened (called from the vehicles' ``step``)."""
        if self.solved_step == self.step:  # the first vehicle stepping ends the step
            self.step += 1
        self.sim_dt = dt

    def decide(self, road, vehicle: GameVehicle) -> float:
        """The acceleration of ``vehicle`` this step [m/s^2] (solving all the road's games first if due)."""
        if self.solved_step != self.step or vehicle._decided_step != self.step:
            self._solve(road)
        return vehicle._acceleration

    # -- one batched solve -------------------------------------------------------------------
    def _solve(self, road) -> None:
        cfg = self.config
        rows, x0, theta, warm = [], [], [], []
        vehicles = [v for v in road.vehicles if isinstance(v, GameVehicle) and v.GAME == cfg and not v.crashed]
        for v in vehicles:
            lanes = [v.lane_index]
            if v.target_lane_index is not None and v.target_lane_index != v.lane_index:
                lanes.append(v.target_lane_index)
            for lane_index in lanes:
                row = _game_row(road, v, lane_index, cfg, v.INTERACTION_RANGE)
                if row is None:
                    continue
                rows.append((v, lane_index) + row[:2])
                x0.append(row[2])
                theta.append(row[3])
                warm.append(v._warm.get(lane_index))
        for v in vehicles:
            v._decided_step, v._acceleration, v._fallback = self.step, np.inf, False
        if rows:
            sol = self._batched_solve(np.array(x0), np.array(theta), [
                w if w is not None and w[0] == r[2] and w[1] is r[3] else None for w, r in zip(warm, rows)])
            accel = sol.controls[:, 0, :].cpu().numpy()  # (B, 2): both players' first controls
            converged = sol.converged.cpu().numpy()
            self.stats.solves += 1
            self.stats.games += len(rows)
            self.stats.iterations += int(sol.iterations.sum())
            for b, (v, lane_index, role, other) in enumerate(rows):
                if converged[b]:
                    a = float(accel[b, role])
                    v._warm[lane_index] = (role, other, sol.unknowns[b], sol.slacks[b], sol.multipliers[b])
                else:
                    a = _idm_acceleration(road, v, lane_index)
                    v._warm.pop(lane_index, None)
                    v._fallback = True
                v._acceleration = min(v._acceleration, a)
        for v in vehicles:
            if not np.isfinite(v._acceleration):  # no game applied (e.g. off the road network)
                v._acceleration = _idm_acceleration(road, v, v.lane_index)
                v._fallback = True
            self.stats.decisions += 1
            self.stats.fallbacks += int(v._fallback)
        self.solved_step = self.step

    def _batched_solve(self, x0: np.ndarray, theta: np.ndarray, warm: list):
        x0_t = torch.as_tensor(x0, dtype=torch.float64)
        theta_t = torch.as_tensor(theta, dtype=torch.float64)
        warm_start = None
        valid = torch.tensor([w is not None for w in warm])
        if valid.any():
            st = self.game.structure
            B = len(warm)
            U = torch.zeros(B, st.M, dtype=torch.float64)
            s = torch.ones(B, st.T, st.nc_stage, dtype=torch.float64)
            lam = torch.ones(B, st.T, st.nc_stage, dtype=torch.float64)
            for b, w in enumerate(warm):
                if w is not None:
                    U[b], s[b], lam[b] = w[2], w[3], w[4]
            warm_start = WarmStart(U, s, lam, valid)
            stages = self._stages_per_step()
            if stages:
                warm_start = shift_warm_start(self.game, warm_start, stages)
        with torch.no_grad():
            return solve(self.game, x0_t, theta_t, warm_start=warm_start, options=self.options)

    def _stages_per_step(self) -> int:
        """Whole game stages per simulation step (0: reuse the previous plan unshifted)."""
        if self.sim_dt is None:
            return 0
        return round(self.sim_dt / self.config.dt) if self.sim_dt >= 0.5 * self.config.dt else 0


def _game_row(road, v: GameVehicle, lane_index, cfg: HighwayConfig, reach: float):
    """``(role, other, x0, theta)`` of ``v``'s game in lane ``lane_index``; ``None`` if that lane is unknown.

    ``x0 = (p_front, v_front, p_rear, v_rear)`` in meters along the lane relative to ``v``,
    ``theta = (v_ref of the front player, v_des of the rear player)``; ``role`` is ``v``'s
    player index (0 front, 1 rear), ``other`` the vehicle it plays against (or ``None``)."""
    try:
        lane = road.network.get_lane(lane_index)
    except (KeyError, IndexError):
        return None
    front, rear = road.neighbour_vehicles(v, lane_index)
    speed = float(np.clip(v.speed, 0.0, cfg.max_speed))
    desired = v.desired_speed(lane)

    def gap_to(other):
        d = v.lane_distance_to(other, lane) if other is not None else np.nan
        return d if np.isfinite(d) and 0.0 < abs(d) <= reach else None

    def speed_of(other):
        return float(np.clip(other.speed, 0.0, cfg.max_speed))

    d = gap_to(front)
    if d is not None and d > 0:
        return 1, front, (d, speed_of(front), 0.0, speed), (speed_of(front), desired)
    d = gap_to(rear)
    if d is not None and d < 0:
        return 0, rear, (0.0, speed, d, speed_of(rear)), (desired, speed_of(rear))
    # nobody to interact with: a phantom rear player out of reach, standing still
    return 0, None, (0.0, speed, -10.0 * reach, 0.0), (desired, 0.0)


def _idm_acceleration(road, v: GameVehicle, lane_index) -> float:
    front, rear = road.neighbour_vehicles(v, lane_index)
    return float(IDMVehicle.acceleration(v, ego_vehicle=v, front_vehicle=front, rear_vehicle=rear))


def coordinator(road, config: HighwayConfig, options: SolverOptions | None = None) -> TrafficGames:
    """The road's coordinator for game vehicles of ``config`` (created on first use, stored on the road)."""
    table = getattr(road, _ATTRIBUTE, None)
    if table is None:
        table = {}
        setattr(road, _ATTRIBUTE, table)
    if config not in table:
        table[config] = TrafficGames(config, options)
    return table[config]


def traffic_statistics(road) -> TrafficStatistics:
    """Summed counters of all game-playing traffic of ``road`` (``env.unwrapped.road``)."""
    total = TrafficStatistics()
    for games in getattr(road, _ATTRIBUTE, {}).values():
        total += games.stats
    return total


class GameVehicle(IDMVehicle):
    """A highway-env vehicle whose longitudinal control is the highway game (module docstring).

    Class attributes (override in a subclass): ``GAME`` the game's ``HighwayConfig`` (its
    ``slow_mode``/``fast_mode`` x ``max_speed`` and ``mode_std`` are the desired-speed prior);
    ``FAST_PROBABILITY`` the weight of the fast mode; ``INTERACTION_RANGE`` [m] beyond which
    other vehicles are ignored; ``LANE_CHANGE`` MOBIL lane changes on or off; ``SOLVER_OPTIONS``.
    The hidden desired speed is ``target_speed`` (drawn at creation from the road's seeded
    generator; an environment that sets ``target_speed`` overrides it) and its mode
    ``desired_speed_mode`` (0 slow, 1 fast; -1 when set from outside)."""

    GAME: HighwayConfig = TRAFFIC_GAME
    FAST_PROBABILITY: float = 0.5
    INTERACTION_RANGE: float = 100.0  #: [m]
    LANE_CHANGE: bool = True
    SOLVER_OPTIONS: SolverOptions | None = None
    #: the colour (RGB) highway-env's viewer draws game vehicles in, so that they stand out from
    #: its IDM traffic (blue); a crashed one is drawn red as any vehicle, and a colour set from
    #: outside (``vehicle.color = ...``, as highway-env's regulated roads do) wins
    COLOR: tuple[int, int, int] = (150, 80, 200)
    _color_override = None

    @property
    def color(self):
        """What highway-env's ``VehicleGraphics.get_color`` draws (``None``: its own rule, red once crashed)."""
        if self._color_override is not None:
            return self._color_override
        return None if self.crashed else self.COLOR

    @color.setter
    def color(self, value):
        self._color_override = value

    def __init__(self, road, position, heading: float = 0, speed: float = 0, target_lane_index=None,
                 target_speed: float | None = None, route=None, enable_lane_change: bool | None = None,
                 timer: float | None = None):
        super().__init__(road, position, heading, speed, target_lane_index, target_speed, route,
                         self.LANE_CHANGE if enable_lane_change is None else enable_lane_change, timer)
        self._warm: dict = {}  # lane index -> (role, other vehicle, U, slacks, multipliers)
        self._decided_step, self._acceleration, self._fallback = -1, 0.0, False
        if target_speed is None:
            rng = road.np_random
            self.desired_speed_mode = int(rng.random() < self.FAST_PROBABILITY)
            prior = coordinator(road, self.GAME, self.SOLVER_OPTIONS).scenario  # the highway scenario's prior
            self.target_speed = float(prior.desired_speeds(rng, np.array([self.desired_speed_mode]))[0])
        else:
            self.desired_speed_mode = -1

    def desired_speed(self, lane=None) -> float:
        """The hidden desired speed [m/s], capped by the lane's speed limit (as IDM caps its target)."""
        v = float(np.clip(self.target_speed, 0.0, self.GAME.max_speed))
        lane = lane if lane is not None else self.lane
        if lane is not None and lane.speed_limit is not None:
            v = min(v, float(lane.speed_limit))
        return v

    def act(self, action=None):
        if self.crashed:
            return
        act = {}
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        act["steering"] = float(np.clip(self.steering_control(self.target_lane_index),
                                        -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))
        games = coordinator(self.road, self.GAME, self.SOLVER_OPTIONS)
        act["acceleration"] = float(np.clip(games.decide(self.road, self), -self.ACC_MAX, self.ACC_MAX))
        Vehicle.act(self, act)  # skip ControlledVehicle.act, which would override the command

    def step(self, dt: float):
        coordinator(self.road, self.GAME, self.SOLVER_OPTIONS).advance(dt)
        super().step(dt)


class GameVehicleNoLaneChange(GameVehicle):
    """``GameVehicle`` that keeps its lane (MOBIL lane changes disabled)."""

    LANE_CHANGE = False
