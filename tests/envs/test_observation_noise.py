"""Observation noise (``observation_noise``): what is noisy, what stays exact, seeding, bounds."""
import gymnasium as gym
import numpy as np
import pytest
from bayes_inverse.envs import intersection_v0, make_scenario
from bayes_inverse.envs.datasets import WindowDataset, generate_dataset
from bayes_inverse.envs.noise import NOISE_BOUND_SIGMAS
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv
from pettingzoo.test import parallel_api_test

import bayes_inverse  # noqa: F401

STD = 0.05


def _rollout(noise, seed=3, steps=12, env_id="BayesInverse/Intersection-v0"):
    env = gym.make(env_id, observation_noise=noise)
    obs, _ = env.reset(seed=seed)
    frames, rewards = [obs], []
    zero = np.zeros(env.action_space.shape, np.float32)
    for _ in range(steps):
        obs, r, *_ = env.step(zero)
        frames.append(obs)
        rewards.append(r)
    return env.unwrapped, np.stack(frames), np.array(rewards)


def test_only_the_humans_observed_components_are_noisy_and_the_world_is_not():
    env, noisy, r_noisy = _rollout(STD)
    _, exact, r_exact = _rollout(0.0)
    lay = env.layout
    names = np.array(lay.names)
    differs = (noisy != exact).any(0)
    human_obs = {f"human.{c}" for c in ("px", "py", "th")}
    expected = np.array([n.split("/")[-1] in human_obs for n in names])
    np.testing.assert_array_equal(differs, expected)  # robot state, human speed, valid, known: exact
    np.testing.assert_array_equal(r_noisy, r_exact)  # rewards (and so the states) are the true ones
    np.testing.assert_array_equal(env.sim.states[0, :13].numpy(), _rollout(0.0)[0].sim.states[0, :13].numpy())


def test_one_draw_per_step_and_component_is_reused_in_window_state_and_before():
    env, frames, _ = _rollout(STD, steps=20)
    lay, sc = env.layout, env.scenario
    W = sc.window
    parts = [lay.split(o) for o in frames]
    checked = range(W, len(frames))
    assert len(checked) == 6
    for t in checked:
        p = parts[t]
        for k in range(W):  # window entry k is the observation of step t - W + 1 + k
            np.testing.assert_array_equal(p["window"][k], sc.observe(parts[t - W + 1 + k]["state"]))
        np.testing.assert_array_equal(p["before"], parts[t - W]["state"])


def test_the_noise_has_the_given_standard_deviation_per_feature():
    std = np.array([0.0, 0.02, 0.1, 0.05])  # robot.py (never noisy for the robot), human px, py, th
    env = BayesInverseVectorEnv(num_envs=64, observation_noise=std)
    env.reset(seed=0)
    z = env.sim.noise.numpy()  # (B, steps + 1, F)
    np.testing.assert_allclose(z.std(axis=(0, 1)), std, rtol=0.05)
    assert np.abs(z.mean(axis=(0, 1))).max() < 0.01
    obs = env._obs()
    clean = env.layout.build(env.sim.state, *env.sim.window(), env.sim.theta)
    d = obs - clean
    np.testing.assert_allclose(d[:, env.layout.names.index("state/human.py")], z[:, 0, 2])
    assert (d[:, env.layout.names.index("state/robot.py")] == 0).all()


def test_seeded_and_independent_of_batch_mates():
    single = gym.make("BayesInverse/Intersection-v0", observation_noise=STD)
    o_single, _ = single.reset(seed=8)
    zero = np.zeros((3, 2), np.float32)
    runs = []
    for seeds in ([7, 8, 9], [1, 8, 2]):
        v = BayesInverseVectorEnv(num_envs=3, observation_noise=STD)
        obs, _ = v.reset(seed=seeds)
        frames = [obs[1]]
        for _ in range(5):
            obs, *_ = v.step(zero)
            frames.append(obs[1])
        runs.append(np.stack(frames))
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0][0], o_single)
    again, _ = gym.make("BayesInverse/Intersection-v0", observation_noise=STD).reset(seed=8)
    np.testing.assert_array_equal(again, o_single)


def test_an_autoreset_episode_draws_new_noise_and_the_others_keep_theirs():
    v = BayesInverseVectorEnv(num_envs=2, scenario="highway", observation_noise=0.5)
    v.reset(seed=[4, 5])
    before = v.sim.noise.clone()
    v.sim.reset_episodes([1], [np.random.default_rng(9)])
    assert (v.sim.noise[0] == before[0]).all() and not (v.sim.noise[1] == before[1]).all()


def test_noisy_observations_stay_in_the_widened_space():
    sc = make_scenario("intersection")
    big = 0.3
    env = BayesInverseVectorEnv(num_envs=16, observation_noise=big)
    exact = BayesInverseVectorEnv(num_envs=16)
    lo, hi = env.single_observation_space.low, exact.single_observation_space.low
    names = np.array(env.layout.names)
    widened = lo != hi
    assert all(n.split("/")[-1] in {"human.px", "human.py", "human.th"} for n in names[widened])
    np.testing.assert_allclose((hi - lo)[widened], NOISE_BOUND_SIGMAS * big)
    obs, _ = env.reset(seed=0)
    for _ in range(sc.episode_steps):
        assert env.observation_space.contains(obs.astype(env.observation_space.dtype))
        obs, *_ = env.step(np.zeros((16, 2), np.float32))


@pytest.mark.parametrize("bad", [-0.1, [0.1, 0.2], float("nan"), "0.1", True])
def test_bad_noise_is_a_clear_error(bad):
    with pytest.raises(ValueError, match="observation_noise"):
        BayesInverseVectorEnv(num_envs=1, observation_noise=bad)


def test_gymnasium_checker_passes_with_noise():
    from gymnasium.utils.env_checker import check_env

    check_env(gym.make("BayesInverse/Highway-v0", observation_noise=0.5).unwrapped, skip_render_check=True)


def test_pettingzoo_humans_observe_the_robot_with_noise_and_themselves_exactly():
    env = intersection_v0.parallel_env(external_humans=True, observation_noise=STD)
    clean = intersection_v0.parallel_env(external_humans=True)
    obs, _ = env.reset(seed=2)
    obs0, _ = clean.reset(seed=2)
    names = np.array(env._layouts["human"].names)
    differs = obs["human"] != obs0["human"]
    assert set(names[differs]) == {"state/robot.py", "before/robot.py"} | {f"window[{k}]/robot.py" for k in range(env.scenario.window)}
    parallel_api_test(intersection_v0.parallel_env(external_humans=True, observation_noise=STD), num_cycles=4)


def test_a_noisy_dataset_is_the_clean_one_plus_consistent_noise(tmp_path):
    sc = make_scenario("intersection")
    clean, _ = generate_dataset(sc, episodes=2, seed=5, progress=False)
    noisy, summary = generate_dataset(sc, episodes=2, seed=5, observation_noise=STD, progress=False)
    assert summary["observation_noise"] == [STD] * 4
    d = noisy.windows - clean.windows
    assert (d[..., 0] == 0).all() and (d[..., 1:] != 0).all()  # robot.py exact, the human's features noisy
    np.testing.assert_allclose(d[..., 1:].std(), STD, rtol=0.15)
    # window k + 1's first entry and window k's second are the same observation (same draw)
    np.testing.assert_array_equal(noisy.windows[1:60, 0], noisy.windows[:59, 1])
    # `before` of window k + 1 is the state of window k's first entry: the same draw there too
    xi = [sc.game.structure.xoff[c.player] + c.component for c in sc.observed]
    np.testing.assert_array_equal(noisy.before[1:60][:, xi], noisy.windows[:59, 0])
    path = noisy.save(tmp_path / "noisy")
    back = WindowDataset.load(path, sc)
    np.testing.assert_array_equal(back.observation_noise, [STD] * 4)
    assert (WindowDataset.load(clean.save(tmp_path / "clean"), sc).observation_noise == 0).all()


def test_noise_leaves_the_episodes_drawn_as_they_are():
    """The noise streams are spawned, not drawn, from the episodes' generators: later resets and
    autoresets start the same episodes with noise as without."""
    envs = {s: gym.make("BayesInverse/Highway-v0", observation_noise=s).unwrapped for s in (0.0, 0.5)}
    starts = {s: [] for s in envs}
    for s, env in envs.items():
        env.reset(seed=11)
        for _ in range(3):
            env.reset()
            starts[s].append(np.concatenate([env.sim.states[0, 0].numpy(), env.sim.theta[0].numpy()]))
    np.testing.assert_array_equal(np.stack(starts[0.0]), np.stack(starts[0.5]))
    vec = {s: BayesInverseVectorEnv(num_envs=2, scenario="highway", observation_noise=s) for s in (0.0, 0.5)}
    for v in vec.values():
        v.reset(seed=[1, 2])
        v.sim.reset_episodes([0], v._episode_rngs[:1])
    np.testing.assert_array_equal(vec[0.0].sim.states[:, 0].numpy(), vec[0.5].sim.states[:, 0].numpy())


def test_a_noisy_reset_without_a_generator_fails_before_changing_anything():
    sim = BayesInverseVectorEnv(num_envs=2, scenario="highway", observation_noise=0.5).sim
    sim.reset(np.random.default_rng(0))
    before = sim.states.clone()
    with pytest.raises(ValueError, match="need a generator"):
        sim.reset(None, x0=before[:, 0].numpy(), theta=sim.theta.numpy())
    with pytest.raises(ValueError, match="need a generator"):
        sim.reset_episodes([1], None, x0=before[1:, 0].numpy(), theta=sim.theta[1:].numpy())
    assert (sim.states == before).all()


def test_a_noise_free_dataset_file_has_no_noise_field(tmp_path):
    sc = make_scenario("highway")
    data, _ = generate_dataset(sc, episodes=1, seed=0, progress=False)
    with np.load(data.save(tmp_path / "d"), allow_pickle=False) as f:
        assert "observation_noise" not in f.files
    with pytest.raises(ValueError, match="may not replace"):
        data.save(tmp_path / "e", extra={"observation_noise": np.zeros(2)})
