"""Game-playing vehicles in highway-env (``envs/highway_traffic.py``)."""
import numpy as np
import pytest
import torch

pytest.importorskip("highway_env")
import gymnasium as gym
from bayes_inverse.envs import highway_traffic as ht
from bayes_inverse.solver import SolverOptions, solve

PATH = "bayes_inverse.envs.highway_traffic.GameVehicle"
# 5 Hz simulation = policy frequency: 200 env steps are 200 simulation steps (40 s)
CONFIG = {"other_vehicles_type": PATH, "vehicles_count": 8, "simulation_frequency": 5, "policy_frequency": 5,
          "duration": 1000}


def drive(env_id, steps=200, seed=0, config=CONFIG, check=None):
    """``steps`` env steps (ego: IDLE), resetting on termination; summed traffic counters."""
    env = gym.make(env_id, config=dict(config))
    env.reset(seed=seed)
    stats, unobstructed_for = ht.TrafficStatistics(), {}
    speeds = []
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(1)
        road = env.unwrapped.road
        if check is not None:
            check(road, unobstructed_for)
        speeds.append([v.speed for v in road.vehicles])
        if term or trunc:
            stats += ht.traffic_statistics(road)
            env.reset()
            unobstructed_for.clear()
    stats += ht.traffic_statistics(env.unwrapped.road)
    env.close()
    return stats, speeds


def speed_check(errors):
    """Vehicles without anyone ahead within reach, in their lane and not changing lanes, for 5 s, drive at their desired speed."""
    def check(road, unobstructed_for):
        for v in road.vehicles:
            if not isinstance(v, ht.GameVehicle) or v.crashed:
                continue
            front, _ = road.neighbour_vehicles(v, v.lane_index)
            gap = v.lane_distance_to(front) if front is not None else np.inf
            free = (not np.isfinite(gap) or gap > v.INTERACTION_RANGE) and v.target_lane_index == v.lane_index
            unobstructed_for[v] = unobstructed_for.get(v, 0) + 1 if free else 0
            if unobstructed_for[v] >= 25:
                errors.append(abs(v.speed - v.desired_speed()))
    return check


@pytest.mark.parametrize("env_id", ["highway-v0", "merge-v0"])
def test_game_traffic_drives_highway_env(env_id):
    torch.set_num_threads(1)
    errors = []
    stats, _ = drive(env_id, check=speed_check(errors))
    assert stats.solves == 200  # one batched solve per simulation step, for all game vehicles
    assert stats.decisions >= 200 * 3  # several game vehicles
    assert stats.games >= stats.decisions
    assert stats.fallback_rate < 0.01
    assert len(errors) > 20 and max(errors) < 0.2


def test_seeded_traffic_is_reproducible():
    a = drive("highway-v0", steps=15, seed=3)[1]
    b = drive("highway-v0", steps=15, seed=3)[1]
    assert a == b


def test_desired_speeds_follow_the_prior():
    env = gym.make("highway-v0", config={"other_vehicles_type": PATH, "vehicles_count": 400})
    env.reset(seed=0)
    cars = [v for v in env.unwrapped.road.vehicles if isinstance(v, ht.GameVehicle)]
    modes = np.array([v.desired_speed_mode for v in cars])
    speeds = np.array([v.target_speed for v in cars])
    cfg = ht.GameVehicle.GAME
    assert abs(modes.mean() - ht.GameVehicle.FAST_PROBABILITY) < 0.08
    for m, frac in ((0, cfg.slow_mode), (1, cfg.fast_mode)):
        assert abs(speeds[modes == m].mean() - frac * cfg.max_speed) < 0.3
        assert abs(speeds[modes == m].std() - cfg.mode_std) < 0.2


def test_accelerations_are_each_vehicles_own_game():
    """The batched solve gives each vehicle the first control of its own game, solved alone."""
    env = gym.make("highway-v0", config=CONFIG)
    env.reset(seed=1)
    for _ in range(10):
        env.step(1)
    road = env.unwrapped.road
    games = ht.coordinator(road, ht.GameVehicle.GAME)
    games._solve(road)  # this step's games, from the current states
    checked = 0
    for v in road.vehicles:
        if not isinstance(v, ht.GameVehicle) or v.target_lane_index != v.lane_index:
            continue
        role, _, x0, theta = ht._game_row(road, v, v.lane_index, games.config, v.INTERACTION_RANGE)
        alone = solve(games.game, torch.tensor([x0], dtype=torch.float64), torch.tensor([theta], dtype=torch.float64))
        assert bool(alone.converged[0])
        assert v._acceleration == pytest.approx(float(alone.controls[0, 0, role]), abs=1e-4)
        checked += 1
    assert checked >= 3


class _Failing(ht.GameVehicle):
    SOLVER_OPTIONS = SolverOptions(max_iter=1, retry=False)


def test_failed_games_fall_back_to_idm_and_are_counted():
    config = dict(CONFIG, other_vehicles_type=f"{__name__}._Failing")
    stats, _ = drive("highway-v0", steps=5, config=config)
    assert stats.decisions > 0 and stats.fallbacks == stats.decisions


def test_lane_changes_can_be_disabled():
    config = dict(CONFIG, other_vehicles_type="bayes_inverse.envs.highway_traffic.GameVehicleNoLaneChange")
    env = gym.make("highway-v0", config=config)
    env.reset(seed=0)
    lanes = {v: v.lane_index for v in env.unwrapped.road.vehicles if isinstance(v, ht.GameVehicle)}
    for _ in range(30):
        env.step(1)
    assert all(v.lane_index == lane for v, lane in lanes.items())


def test_highway_renders_through_highway_env_graphics():
    env = gym.make("BayesInverse/Highway-v0", render_mode="rgb_array", renderer="highway-env")
    env.reset(seed=0)
    first = env.render()
    for _ in range(5):
        env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    frame = env.render()
    assert frame.shape == (150, 600, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 4  # road, markings and two vehicles
    assert (first != frame).any()  # the view follows the vehicles
    env.close()


def test_unknown_renderer_is_a_clear_error():
    with pytest.raises(ValueError, match="renderer must be one of"):
        gym.make("BayesInverse/Intersection-v0", renderer="highway-env")


def test_game_vehicles_are_drawn_in_their_own_colour():
    """highway-env's viewer takes a vehicle's colour from ``VehicleGraphics.get_color``: game
    vehicles get theirs, IDM ones keep highway-env's blue, a crashed game vehicle turns red and
    a colour set from outside wins."""
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.graphics import VehicleGraphics

    env = gym.make("highway-v0", config=dict(CONFIG, other_vehicles_type=PATH))
    env.reset(seed=0)
    road = env.unwrapped.road
    game = [v for v in road.vehicles if isinstance(v, ht.GameVehicle)]
    assert game and all(VehicleGraphics.get_color(v) == ht.GameVehicle.COLOR for v in game)
    idm = IDMVehicle(road, game[0].position + np.array([50.0, 0.0]))
    assert VehicleGraphics.get_color(idm) == VehicleGraphics.BLUE != ht.GameVehicle.COLOR
    game[0].crashed = True
    assert VehicleGraphics.get_color(game[0]) == VehicleGraphics.RED
    game[1].color = (1, 2, 3)
    assert VehicleGraphics.get_color(game[1]) == (1, 2, 3)
    env.close()
