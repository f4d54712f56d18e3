"""Episode semantics: contact, termination, success, and episodes that end and restart on their own."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from bayes_inverse.envs import BatchedSimulation
from bayes_inverse.envs.gym_env import BayesInverseEnv
from bayes_inverse.envs.parallel_env import BayesInverseParallelEnv
from bayes_inverse.envs.scenarios import (
    HighwayConfig,
    HighwayScenario,
    IntersectionConfig,
    IntersectionScenario,
    make_scenario,
)
from bayes_inverse.envs.shell import add_success
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv

#: a highway start where the human (20 m/s) is 8 m behind a standing robot: contact within a few steps
RAMMED = np.array([20.0, 0.0, 12.0, 20.0])


def _highway_x0(n: int, rammed: tuple[int, ...]) -> np.ndarray:
    x0 = np.tile([30.0, 10.0, 0.0, 10.0], (n, 1))
    x0[list(rammed)] = RAMMED
    return x0


def test_contact_definitions():
    hw = make_scenario("highway")
    x = torch.tensor([[20.0, 0, 16.0, 0], [20.0, 0, 14.0, 0], [20.0, 0, 30.0, 0]], dtype=torch.float64)
    assert hw.contact(x).tolist() == [True, False, True]  # 4 m gap; 6 m gap; the human past the robot
    it = make_scenario("intersection")
    r = it.contact_distance
    assert r == it.settings.game.geometry.vehicle_radius
    x = torch.zeros(2, 8, dtype=torch.float64)
    x[0, 4], x[1, 4] = 0.9 * r, 1.1 * r
    assert it.contact(x).tolist() == [True, False]
    mg = make_scenario("merge")
    x = torch.tensor([[0.0, 12, 3.0, 12], [-40.0, 12, -40.0, 12]], dtype=torch.float64)
    assert mg.contact(x).tolist() == [True, False]  # merged 3 m apart; side by side, lanes 8 m apart


def test_gym_env_terminates_on_contact_and_refuses_to_go_on():
    env = BayesInverseEnv("highway")
    env.reset(seed=0, options={"x0": RAMMED})
    for k in range(10):  # noqa: B007 (k is read after the loop)
        _, _, terminated, truncated, info = env.step(np.array([-8.0], dtype=np.float32))
        if terminated:
            break
    assert terminated and not truncated and info["contact"] and info["contact_steps"] == 1
    assert "is_success" not in info  # the highway has no goal
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1, dtype=np.float32))
    # the same episode without termination goes on in contact
    env = BayesInverseEnv("highway", terminate_on_contact=False)
    env.reset(seed=0, options={"x0": RAMMED})
    flags = [env.step(np.array([-8.0], dtype=np.float32))[2:4] for _ in range(k + 3)]
    assert not any(t or u for t, u in flags) and env.sim.contact_steps[0] >= 1


def test_is_success_at_the_episode_end():
    """In the info of the last step only; true where the robot ends within goal_tolerance of its goal
    with no contact."""
    sc = IntersectionScenario(IntersectionConfig(episode_steps=3))
    env = BayesInverseEnv("intersection", scenario_kwargs={"config": sc.settings})
    env.reset(seed=1)
    infos = [env.step(np.zeros(2, dtype=np.float32))[4] for _ in range(3)]
    assert all("is_success" not in i for i in infos[:-1]) and infos[-1]["is_success"] is False  # 3 steps from the start
    x0, theta, modes = sc.sample_episodes(np.random.default_rng(0), 2)
    goal = sc.goal_position(torch.as_tensor(theta))
    x0[0, :2], x0[:, 2] = goal[0].numpy() + 0.5 * sc.goal_tolerance, 0.0  # episode 0 stands near its goal
    sim = BatchedSimulation(sc, 2)
    sim.reset(None, x0=x0, theta=theta, modes=modes)
    for _ in range(3):
        sim.step({0: np.zeros((2, 2))})
    assert [add_success({}, sim, i)["is_success"] for i in range(2)] == [True, False]
    sim.contact_steps[0] = 1  # had it touched a human on the way, no success
    assert add_success({}, sim, 0)["is_success"] is False
    assert "is_success" not in add_success({}, _highway_sim(), 0)  # no goal, no key


def _highway_sim():
    sim = BatchedSimulation(make_scenario("highway"), 1)
    sim.reset(np.random.default_rng(0))
    return sim


def test_core_restarts_some_episodes_while_the_others_go_on():
    """``reset_episodes`` restarts episode 1 at step 4; episode 0 goes on exactly as in a batch where
    nothing restarted, and the restarted episode is what a fresh simulation of it gives."""
    sc = make_scenario("highway")
    x0, theta, modes = sc.sample_episodes(np.random.default_rng(3), 3)
    ref = BatchedSimulation(sc, 2, external=())
    ref.reset(None, x0=x0[:2], theta=theta[:2], modes=modes[:2])
    sim = BatchedSimulation(sc, 2, external=())
    sim.reset(None, x0=x0[:2], theta=theta[:2], modes=modes[:2])
    for _ in range(4):
        ref.step({})
        sim.step({})
    sim.reset_episodes([1], None, x0=x0[2:], theta=theta[2:], modes=modes[2:])
    assert sim.times.tolist() == [4, 0] and sim.modes[1] == modes[2]
    with pytest.raises(RuntimeError, match="different times"):
        _ = sim.t
    fresh = BatchedSimulation(sc, 1, external=())
    fresh.reset(None, x0=x0[2:], theta=theta[2:], modes=modes[2:])
    for _ in range(6):
        ref.step({})
        sim.step({})
        fresh.step({})
    torch.testing.assert_close(sim.states[0], ref.states[0], rtol=0, atol=1e-9)
    torch.testing.assert_close(sim.states[1, :7], fresh.states[0, :7], rtol=0, atol=1e-9)
    # an inactive episode keeps its state, time and counters
    before = sim.states[1].clone()
    res = sim.step({}, active=np.array([True, False]))
    assert sim.times.tolist() == [11, 6] and torch.equal(sim.states[1], before) and float(res.rewards[1].abs().sum()) == 0
    with pytest.raises(ValueError, match="indices"):
        sim.reset_episodes([2], None)
    with pytest.raises(ValueError, match="boolean mask"):
        sim.step({}, active=[1, 0])


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_vector_env_ends_and_restarts_episodes_one_by_one(mode):
    B = 3
    env = BayesInverseVectorEnv(num_envs=B, scenario="highway", autoreset_mode=mode)
    assert env.metadata["autoreset_mode"].value == mode
    obs, info = env.reset(seed=0, options={"x0": _highway_x0(B, (1,))})
    brake = np.full((B, 1), -8.0, dtype=np.float32)
    for k in range(10):  # noqa: B007 (k is read after the loop)
        obs, rew, term, trunc, info = env.step(brake)
        if term.any():
            break
    assert term.tolist() == [False, True, False] and not trunc.any()
    if mode == "SameStep":  # restarted at once: the new episode's first observation, the last in final_obs
        assert info["_final_obs"].tolist() == [False, True, False] and env.sim.times.tolist() == [k + 1, 0, k + 1]
        assert info["final_info"]["contact"][1] and info["t"][1] == 0
        np.testing.assert_array_equal(obs[1], env._obs()[1])
        obs, rew, term, trunc, info = env.step(brake)
        assert env.sim.times.tolist() == [k + 2, 1, k + 2]
    else:  # the next step restarts it, ignores its action, zero reward and no flags
        assert env.sim.times.tolist() == [k + 1] * B
        obs, rew, term, trunc, info = env.step(brake)
        assert env.sim.times.tolist() == [k + 2, 0, k + 2] and rew[1] == 0 and not term[1] and not trunc[1]
        assert info["t"].tolist() == [k + 2, 0, k + 2] and info["contact_steps"][1] == 0
    assert not np.isin(info["human_solver_converged"], [False]).any()


def test_vector_env_truncates_each_episode_at_its_own_length():
    """After a restart the episodes are out of step; each is truncated at its own episode length."""
    B, S = 2, 6
    sc = HighwayScenario(HighwayConfig(episode_steps=S))
    env = BayesInverseVectorEnv(num_envs=B, scenario=sc)
    env.reset(seed=0, options={"x0": _highway_x0(B, (0,))})
    brake = np.full((B, 1), -8.0, dtype=np.float32)
    ends = []
    for step in range(2 * S + 2):
        _, _, term, trunc, _ = env.step(brake)
        ends += [(step, i, "term" if term[i] else "trunc") for i in range(B) if term[i] or trunc[i]]
    first = ends[0]
    assert first[1] == 0 and first[2] == "term"
    assert (S - 1, 1, "trunc") in ends  # episode 1 runs its full length undisturbed
    later = [e for e in ends if e[1] == 0 and e[0] > first[0]]
    assert later  # episode 0 restarted (next step) and ended again on its own


def test_sb3_vec_env_restarts_only_the_finished_episode():
    pytest.importorskip("stable_baselines3")
    from bayes_inverse.envs.sb3_vec_env import SB3VecEnv

    venv = SB3VecEnv(2, "highway")
    venv.env.reset(seed=0, options={"x0": _highway_x0(2, (1,))})
    for _ in range(10):
        venv.step_async(np.full((2, 1), -1.0, dtype=np.float32))
        obs, rew, dones, infos = venv.step_wait()
        if dones.any():
            break
    assert dones.tolist() == [False, True] and "terminal_observation" not in infos[0]
    assert infos[1]["TimeLimit.truncated"] is False and infos[1]["terminal_observation"].shape == obs[1].shape
    assert venv.env.sim.times[1] == 0 and venv.env.sim.times[0] > 0


def test_parallel_env_terminates_every_agent_on_contact():
    env = BayesInverseParallelEnv("highway", external_humans=True)
    env.reset(seed=0, options={"x0": RAMMED})
    for _ in range(10):
        _, _, terms, truncs, infos = env.step({"robot": np.array([-8.0], dtype=np.float32), "human": np.array([0.0], dtype=np.float32)})
        if any(terms.values()):
            break
    assert terms == {"robot": True, "human": True} and not any(truncs.values()) and env.agents == []

