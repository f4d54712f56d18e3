"""Train PPO (stable-baselines3) on a BayesInverse environment and export it for the agent registry.

The environment is the native batched vector env through ``SB3VecEnv`` (all episodes stepped
by one batched game solve of the humans), actions normalized to [-1, 1], observations and
rewards normalized by ``VecNormalize``. The exported policy (``<out>/policy.pt/.json``, plain
tensors and JSON) is what ``make("PPO", scenario)`` loads once copied to
``agents/policies/ppo_<scenario>.pt/.json``; SB3's own ``model.zip`` is kept in ``<out>`` to
continue training. Needs the ``rl`` extra: ``pip install -e ".[rl]"``.

    python recipes/train_ppo.py --num-envs 128 --timesteps 240000 --out runs/ppo_intersection
    python recipes/train_ppo.py --scenario highway --n-steps 40 --num-envs 128 --timesteps 204800

Episodes run their full length unless ``--terminate-on-contact``: every reward is minus a cost,
so ending an episode early on contact would pay off for the policy.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.agents.learned import MLPPolicy, save_policy
from bayes_inverse.envs.sb3_vec_env import SB3VecEnv
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize
from tqdm import tqdm

HIDDEN = (64, 64)  # SB3's default MlpPolicy actor


class Progress(BaseCallback):
    """A tqdm bar over the timesteps, with the mean return of the last finished episodes."""

    def __init__(self, total: int):
        super().__init__()
        self.total, self.returns = total, []

    def _on_training_start(self) -> None:
        self.bar = tqdm(total=self.total, unit="step", desc="PPO", mininterval=5.0)

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        for info in self.locals.get("infos", []):
            if "episode" in info:
                self.returns.append(info["episode"]["r"])
        if self.returns:
            self.bar.set_postfix(ret=f"{np.mean(self.returns[-64:]):.2f}")
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


def export(model: PPO, vecnorm: VecNormalize, scenario, path: Path, extra: dict) -> Path:
    """The actor of ``model`` as a ``LearnedPolicy`` file."""
    net = MLPPolicy(vecnorm.observation_space.shape[0], vecnorm.action_space.shape[0], HIDDEN)
    sb3 = model.policy.state_dict()
    state = {}
    for i in range(len(HIDDEN)):
        for p in ("weight", "bias"):
            state[f"body.{2 * i}.{p}"] = sb3[f"mlp_extractor.policy_net.{2 * i}.{p}"]
    state["action.weight"], state["action.bias"] = sb3["action_net.weight"], sb3["action_net.bias"]
    net.load_state_dict(state)
    return save_policy(path, net, scenario, vecnorm.obs_rms.mean, vecnorm.obs_rms.var, clip_obs=vecnorm.clip_obs,
                       hidden=HIDDEN, extra=extra)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="intersection")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--timesteps", type=int, default=300_000)
    ap.add_argument("--n-steps", type=int, default=75, help="rollout length per env (75: one intersection episode)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (one per process on shared machines)")
    ap.add_argument("--out", default=None, help="run folder (default runs/ppo_<scenario>)")
    ap.add_argument("--terminate-on-contact", action="store_true",
                    help="end episodes on contact (off by default: the rewards are minus costs, so an episode "
                         "that ends early would pay; full-length episodes are also the study's protocol)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(f"runs/ppo_{args.scenario}" if args.out is None else args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = SB3VecEnv(args.num_envs, args.scenario, seed=args.seed, terminate_on_contact=args.terminate_on_contact)
    venv = VecNormalize(VecMonitor(base), norm_obs=True, norm_reward=True, clip_obs=10.0)
    batch = args.num_envs * args.n_steps
    minibatch = batch // 8 if batch % 8 == 0 and batch >= 256 else batch  # 8 minibatches per epoch, if they divide
    model = PPO("MlpPolicy", venv, n_steps=args.n_steps, batch_size=minibatch, n_epochs=10, learning_rate=3e-4,
                gamma=0.99, gae_lambda=0.95, seed=args.seed, device="cpu", verbose=0,
                policy_kwargs={"net_arch": {"pi": list(HIDDEN), "vf": list(HIDDEN)}, "activation_fn": torch.nn.Tanh})
    progress = Progress(args.timesteps)
    t = time.perf_counter()
    model.learn(total_timesteps=args.timesteps, callback=progress)
    wall = time.perf_counter() - t
    model.save(out / "model.zip")
    summary = {"scenario": args.scenario, "timesteps": int(model.num_timesteps), "num_envs": args.num_envs,
               "seed": args.seed, "n_steps": args.n_steps, "terminate_on_contact": args.terminate_on_contact,
               "wall_seconds": wall, "env_steps_per_second": model.num_timesteps / wall,
               "episodes": len(progress.returns),
               "mean_return_last_64_episodes": float(np.mean(progress.returns[-64:])) if progress.returns else None,
               "mean_return_first_64_episodes": float(np.mean(progress.returns[:64])) if progress.returns else None}
    path = export(model, venv, base.scenario, out / "policy", {"training": summary})
    summary["policy"] = str(path)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
