"""Reinforcement-learning benchmark: PPO (stable-baselines3) training rate by route.

Environment steps per second of ``PPO.learn`` (rollouts and updates together, 10 epochs):

- ``single``: ``PPO("MlpPolicy", env)`` on one ``gym.make(...)`` environment wrapped in
  ``RescaleAction`` (SB3 wraps it in its ``DummyVecEnv``): one game solve of the human per step;
- ``sb3_vec_<B>``: ``SB3VecEnv(B, scenario)`` (the native batched vector environment, one
  batched solve of the humans per step for all B episodes), at B = 16 and 128.

Each route learns for about the same number of environment steps, from seed 0, one torch
thread. The last line of the output is one JSON object with all figures (needs the ``rl``
extra).

    python benchmarks/rl.py                      # intersection (about 3 minutes)
    python benchmarks/rl.py --scenario highway
"""
from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np
import torch
from bayes_inverse.envs.sb3_vec_env import SB3VecEnv
from gymnasium.wrappers import RescaleAction
from stable_baselines3 import PPO

import bayes_inverse  # noqa: F401

IDS = {"intersection": "BayesInverse/Intersection-v0", "highway": "BayesInverse/Highway-v0",
       "merge": "BayesInverse/Merge-v0", "intersection4": "BayesInverse/Intersection4-v0"}


def learn_rate(env, n_steps: int, timesteps: int) -> dict:
    """Steps per second of ``PPO.learn`` on ``env`` for ``timesteps`` (whole rollouts)."""
    batch = env.num_envs * n_steps if hasattr(env, "num_envs") else n_steps
    model = PPO("MlpPolicy", env, n_steps=n_steps, batch_size=min(batch, 256), n_epochs=10, seed=0,
                device="cpu", verbose=0)
    t = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    wall = time.perf_counter() - t
    return {"timesteps": int(model.num_timesteps), "seconds": wall, "steps_per_second": model.num_timesteps / wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="intersection", choices=sorted(IDS))
    ap.add_argument("--steps", type=int, default=2048, help="environment steps per route (about)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    out: dict = {"scenario": args.scenario}
    single = RescaleAction(gym.make(IDS[args.scenario]), np.float32(-1.0), np.float32(1.0))
    out["single"] = learn_rate(single, n_steps=256, timesteps=max(256, args.steps // 4))
    print(json.dumps({"single": out["single"]}), flush=True)
    for b in (16, 128):
        n_steps = max(1, args.steps // b)
        out[f"sb3_vec_{b}"] = learn_rate(SB3VecEnv(b, args.scenario, seed=0), n_steps=n_steps, timesteps=b * n_steps)
        print(json.dumps({f"sb3_vec_{b}": out[f"sb3_vec_{b}"]}), flush=True)
    out["ratio_sb3_vec_128_to_single"] = out["sb3_vec_128"]["steps_per_second"] / out["single"]["steps_per_second"]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
