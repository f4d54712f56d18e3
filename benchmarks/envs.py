"""Environment benchmark: step rates and dataset generation time.

- single environment (``BayesInverse/Intersection-v0``, one episode, a game-solving human):
  median step time over an episode with random robot actions;
- native vector environment at B = 256 (``make_vec(..., vectorization_mode="vector_entry_point")``):
  environment steps per second (B per call);
- generation of the full intersection dataset (700 episodes, 42,700 windows) and of the
  highway dataset (770 episodes, 20,020 windows): wall time;
- highway-env's ``highway-v0`` (its defaults: 15 Hz simulation, 1 Hz policy, ego IDLE) with 10
  other vehicles, game-playing (``envs/highway_traffic.py``) against its default IDM traffic:
  env steps/s, both measured in the same run (needs the ``highway`` extra).

The last line of the output is one JSON object with all figures.

    python benchmarks/envs.py            # full (a few minutes)
    python benchmarks/envs.py --quick    # small sizes
    python benchmarks/envs.py --only highway-env
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import generate_dataset
from bayes_inverse.solver import SolverOptions

import bayes_inverse  # noqa: F401


def single_env_step_ms(env_id: str, seed: int, compile: bool = False) -> dict:
    """Median step time over one episode; with ``compile``, the human's solver runs its compiled
    kernels (``SolverOptions(compile=True)``) and one untimed episode compiles them first."""
    env = gym.make(env_id, solver_options=SolverOptions(compile=True)) if compile else gym.make(env_id)
    if compile:
        single_env_episode(env, seed)
    return single_env_episode(env, seed)


def single_env_episode(env, seed: int) -> dict:
    env.reset(seed=seed)
    env.action_space.seed(seed)
    times, iters = [], []
    done = False
    while not done:
        a = env.action_space.sample()
        t = time.perf_counter()
        _, _, term, trunc, info = env.step(a)
        times.append(time.perf_counter() - t)
        iters.append(info["human_solver_iterations"])
        done = term or trunc
    return {"median_step_ms": 1e3 * statistics.median(times), "p90_step_ms": 1e3 * float(np.percentile(times, 90)),
            "mean_solver_iterations": float(np.mean(iters)), "steps": len(times)}


def vector_env_rate(env_id: str, num_envs: int, steps: int, seed: int) -> dict:
    venv = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point")
    venv.reset(seed=seed)
    venv.action_space.seed(seed)
    venv.step(venv.action_space.sample())
    t = time.perf_counter()
    for _ in range(steps):
        venv.step(venv.action_space.sample())
    dt = time.perf_counter() - t
    return {"num_envs": num_envs, "env_steps_per_s": num_envs * steps / dt, "calls_per_s": steps / dt}


def dataset_time(name: str, episodes: int | None, seed: int) -> dict:
    sc = make_scenario(name)
    data, summary = generate_dataset(sc, episodes=episodes, seed=seed, progress=False)
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        path = data.save(Path(d) / "data.npz")
        summary["save_seconds"] = time.perf_counter() - t
        summary["file_mb"] = path.stat().st_size / 1e6
    return summary


def highway_env_rate(vehicle_type: str, vehicles: int, steps: int, seed: int) -> dict:
    """Env steps/s of ``highway-v0`` with ``vehicles`` other vehicles of class path ``vehicle_type``."""
    from bayes_inverse.envs import highway_traffic

    env = gym.make("highway-v0", config={"other_vehicles_type": vehicle_type, "vehicles_count": vehicles,
                                         "duration": 10 * steps})
    env.reset(seed=seed)
    times, stats, resets = [], highway_traffic.TrafficStatistics(), 0
    for _ in range(steps):
        t = time.perf_counter()
        _, _, term, trunc, _ = env.step(1)
        times.append(time.perf_counter() - t)
        if term or trunc:
            stats += highway_traffic.traffic_statistics(env.unwrapped.road)
            env.reset()
            resets += 1
    stats += highway_traffic.traffic_statistics(env.unwrapped.road)
    env.close()
    return {"vehicle_type": vehicle_type, "vehicles": vehicles, "steps": steps, "resets": resets,
            "env_steps_per_s": 1.0 / statistics.median(times), "median_step_ms": 1e3 * statistics.median(times),
            "game_solves": stats.solves, "game_decisions": stats.decisions, "idm_fallbacks": stats.fallbacks,
            "mean_newton_iterations": stats.iterations / max(stats.games, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", choices=["highway-env", "single"], help="run one section only")
    ap.add_argument("--compile", action="store_true",
                    help="also time the single environments with the compiled solver kernels (SolverOptions(compile=True))")
    args = ap.parse_args()
    out = {"single_env": {}, "vector_env": {}, "datasets": {}, "highway_env": {}}
    if args.only == "single":
        single_envs(args, out)
        print(json.dumps(out))
        return
    if args.only != "highway-env":
        native_envs(args, out)
    try:
        import highway_env  # noqa: F401
    except ImportError:
        print("highway-env not installed: skipping highway-v0 (pip install '.[highway]')", flush=True)
    else:
        steps = 10 if args.quick else 40
        for kind, path in (("idm", "highway_env.vehicle.behavior.IDMVehicle"),
                           ("game", "bayes_inverse.envs.highway_traffic.GameVehicle")):
            out["highway_env"][kind] = r = highway_env_rate(path, 10, steps, args.seed)
            print(f"highway-v0, 10 {kind} vehicles: {r['env_steps_per_s']:.2f} env steps/s "
                  f"(median {r['median_step_ms']:.0f} ms), {r['idm_fallbacks']} IDM fallbacks of "
                  f"{r['game_decisions']} decisions", flush=True)
        out["highway_env"]["game_over_idm_step_time"] = (out["highway_env"]["game"]["median_step_ms"]
                                                         / out["highway_env"]["idm"]["median_step_ms"])
    print(json.dumps(out))


def single_envs(args, out: dict) -> None:
    for env_id in ("BayesInverse/Intersection-v0", "BayesInverse/Highway-v0") + (() if args.quick else ("BayesInverse/Intersection4-v0",)):
        for compiled in (False, True) if args.compile else (False,):
            key = env_id + (" (compiled solver)" if compiled else "")
            out["single_env"][key] = r = single_env_step_ms(env_id, args.seed, compile=compiled)
            print(f"{key}: median step {r['median_step_ms']:.1f} ms (p90 {r['p90_step_ms']:.1f} ms)", flush=True)


def native_envs(args, out: dict) -> None:
    single_envs(args, out)
    B = 16 if args.quick else 256
    for env_id in ("BayesInverse/Intersection-v0", "BayesInverse/Highway-v0"):
        out["vector_env"][env_id] = r = vector_env_rate(env_id, B, 5 if args.quick else 20, args.seed)
        print(f"{env_id} x{B}: {r['env_steps_per_s']:.0f} env steps/s", flush=True)
    for name, episodes in (("intersection", 20 if args.quick else None), ("highway", 20 if args.quick else None)):
        out["datasets"][name] = r = dataset_time(name, episodes, args.seed)
        print(f"{name} dataset: {r['episodes']} episodes, {r['windows']} windows in {r['seconds']:.1f} s, "
              f"{r['fallback_steps']} fallback steps", flush=True)


if __name__ == "__main__":
    main()
