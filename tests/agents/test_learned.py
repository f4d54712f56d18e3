"""Learned policies: the PPO agent's file format, and stable-baselines3 on the native vector env."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from bayes_inverse.agents import make
from bayes_inverse.agents.learned import POLICIES, MLPPolicy, load_policy, save_policy
from bayes_inverse.envs import ObservationLayout, make_scenario
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv


def _policy(tmp_path, scenario, seed=0):
    torch.manual_seed(seed)
    dim = ObservationLayout.of(scenario).dim
    net = MLPPolicy(dim, 2)
    return save_policy(tmp_path / "p", net, scenario, np.zeros(dim), np.ones(dim), clip_obs=10.0, hidden=(64, 64))


@pytest.mark.parametrize("name", ["intersection", "highway"])
def test_a_policy_acts_within_the_bounds_and_each_episode_alone(name):
    sc = make_scenario(name)
    env = BayesInverseVectorEnv(num_envs=5, scenario=name)
    agent = make("PPO", sc)  # the shipped one
    obs, info = env.reset(seed=0)
    agent.reset(obs, info)
    m = env.single_action_space.shape[0]
    for _ in range(3):
        u = agent.act(obs, info)
        assert u.shape == (5, m) and (u >= env.single_action_space.low).all() and (u <= env.single_action_space.high).all()
        np.testing.assert_allclose(agent.act(obs[2:3], info)[0], u[2], rtol=0, atol=1e-6)  # alone vs batched
        obs, _, _, _, info = env.step(u)


def test_policy_files_are_checked(tmp_path):
    sc = make_scenario("intersection")
    path = _policy(tmp_path, sc)
    load_policy(path, sc)
    with pytest.raises(ValueError, match="different configuration"):
        load_policy(path, make_scenario("intersection", road_width=0.45))
    bad = tmp_path / "bad"
    bad.mkdir()
    shutil.copy(path, bad / "p.pt")
    meta = json.loads(path.with_suffix(".json").read_text())
    (bad / "p.json").write_text(json.dumps(meta))
    with open(bad / "p.pt", "ab") as f:
        f.write(b"tampered")
    with pytest.raises(ValueError, match="sha256"):
        load_policy(bad / "p.pt", sc)
    with pytest.raises(FileNotFoundError, match="shipped policies"):
        make("PPO", make_scenario("merge"))
    assert (POLICIES / "ppo_intersection.pt").exists() and (POLICIES / "ppo_highway.pt").exists()


def test_sb3_trains_on_the_native_vector_env_and_the_export_matches_it(tmp_path):
    pytest.importorskip("stable_baselines3")
    import importlib.util
    import sys

    from bayes_inverse.envs.sb3_vec_env import SB3VecEnv

    env = SB3VecEnv(3, "highway", seed=0)
    obs = env.reset()
    assert obs.shape == (3, env.observation_space.shape[0]) and obs.dtype == np.float32
    steps = env.scenario.episode_steps
    for k in range(steps):
        env.step_async(np.zeros((3, 1)))
        obs, rew, dones, infos = env.step_wait()
        assert dones.all() == (k == steps - 1)
    assert all(i["TimeLimit.truncated"] and i["terminal_observation"].shape == obs[0].shape for i in infos)
    assert (env.env.layout.split(obs)["valid"] == 0).all()  # the next episode has begun
    np.testing.assert_allclose(env.controls(np.array([[-1.0], [1.0], [0.0]])).ravel(), [-8.0, 8.0, 0.0])

    script = Path(__file__).resolve().parents[2] / "recipes" / "train_ppo.py"
    spec = importlib.util.spec_from_file_location("train_ppo", script)
    train_ppo = importlib.util.module_from_spec(spec)
    sys.modules["train_ppo"] = train_ppo
    spec.loader.exec_module(train_ppo)
    train_ppo.main(["--scenario", "highway", "--num-envs", "4", "--timesteps", "160", "--n-steps", "40",
                    "--out", str(tmp_path / "run")])
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["timesteps"] == 160 and summary["episodes"] == 4
    from stable_baselines3 import PPO

    sc = make_scenario("highway")
    agent = make("PPO", sc, path=tmp_path / "run" / "policy")
    model = PPO.load(tmp_path / "run" / "model.zip", device="cpu")
    venv = BayesInverseVectorEnv(num_envs=4, scenario="highway")
    obs, info = venv.reset(seed=1)
    m = agent.meta
    x = ((obs - np.array(m["obs_mean"])) / np.sqrt(np.array(m["obs_var"]) + 1e-8)).clip(-10, 10).astype(np.float32)
    action, _ = model.predict(x, deterministic=True)
    low, high = venv.single_action_space.low, venv.single_action_space.high
    np.testing.assert_allclose(agent.act(obs, info), low + 0.5 * (np.clip(action, -1, 1) + 1) * (high - low), atol=1e-5)
