import numpy as np
import pytest
from bayes_inverse.agents import CallableAgent, available, make, register_policy, unregister
from bayes_inverse.envs.scenarios import SCENARIOS
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv

AGENTS = ["GT", "B-PinE", "B-MAP", "R-MLE", "BP-MLE", "St-BP", "B-Cont", "R-MLE-ref", "BP-MLE-ref"]


def planned_first_control(agent, sol):
    """The robot's first control in the plan ``sol`` of ``agent``'s planning game, read here from
    the solution's layout (not by the agent's own code): hypothesis 0's ego block of a
    multi-hypothesis game (B-PinE, B-Cont), else the robot's block of the scenario's game."""
    sc = agent.scenario
    if hasattr(agent, "mh"):
        o = sc.game.structure.uoff
        return agent.mh.hypothesis_controls(sol.controls)[:, 0, 0, o[sc.robot]: o[sc.robot + 1]]
    return sol.controls[:, 0, sc.control_slice(sc.robot)]


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
@pytest.mark.parametrize("agent", AGENTS)
def test_every_agent_acts_on_its_plan_inside_the_action_box(scenario, agent):
    """Each step: the action lies in the robot's control box (the env clips nothing), equals the
    first control of the step's plan where its solve converged and the robot's brake where it
    did not (the fallback flag)."""
    import torch

    env = BayesInverseVectorEnv(num_envs=2, scenario=scenario, oracle=True)
    sc = env.scenario
    a = make(agent, sc, seed=0)
    obs, info = env.reset(seed=1)
    a.reset(obs, info)
    dyn = sc.game.dynamics.subsystems[sc.robot]
    low, high = np.asarray(dyn.control_lower, dtype=np.float32), np.asarray(dyn.control_upper, dtype=np.float32)
    steps = sc.window + 2 if scenario != "intersection4" else sc.window + 1  # past the first full window
    for _ in range(steps):
        u = a.act(obs, info)
        assert u.shape == env.action_space.shape and np.isfinite(u).all()
        assert (u >= low).all() and (u <= high).all()
        ok = a.last_solution.converged.numpy()
        np.testing.assert_array_equal(a.last_step["fallback"], ~ok)
        plan = planned_first_control(a, a.last_solution).numpy().astype(np.float32)
        np.testing.assert_array_equal(u[ok], plan[ok])
        brake = sc.safe_controls(torch.as_tensor(a.parse(obs)["state"]))[:, sc.control_slice(sc.robot)].numpy()
        np.testing.assert_array_equal(u[~ok], brake[~ok].astype(np.float32))
        obs, rew, term, trunc, info = env.step(u)
    assert np.isfinite(rew).all() and int(env.sim.clipped.sum()) == 0
    if agent in ("St-BP", "R-MLE", "BP-MLE"):  # the estimate it planned with, for the study's mode statistics
        est = a.last_step["prior_sample" if agent == "St-BP" else "estimates"]
        assert est.shape == (2, len(sc.hidden_indices)) and np.isfinite(est).all()
        if agent == "St-BP":  # its sample, which the episode seeds alone determine
            np.testing.assert_array_equal(est, a.samples_for(a.episode_seeds(2)).numpy())


@pytest.mark.parametrize("agent", ["GT", "B-PinE", "B-MAP", "R-MLE", "BP-MLE", "St-BP"])
def test_a_planner_whose_solve_fails_brakes_and_says_so(agent):
    """A solve forced to fail (one iteration, no retry) is flagged as a fallback step and the
    robot applies its brake, whatever the plan said."""
    import torch
    from bayes_inverse.solver import SolverOptions

    env = BayesInverseVectorEnv(num_envs=2, scenario="intersection", oracle=True)
    sc = env.scenario
    obs, info = env.reset(seed=2)
    for _ in range(sc.window + 1):  # past the GT warm-up, moving
        obs, *_, info = env.step(np.full(env.action_space.shape, [0.05, 0.0], dtype=np.float32))
    a = make(agent, sc, seed=0, solver_options=SolverOptions(max_iter=1, retry=False))
    a.reset(obs, info)
    u = a.act(obs, info)
    assert not a.last_solution.converged.any()
    assert a.last_step["fallback"].all()
    brake = sc.safe_controls(torch.as_tensor(a.parse(obs)["state"]))[:, sc.control_slice(sc.robot)].numpy()
    np.testing.assert_array_equal(u, brake.astype(np.float32))
    assert (u[:, 0] < 0).all()  # a moving robot decelerates


@pytest.mark.parametrize("agent", ["B-PinE", "B-MAP"])
def test_belief_agents_give_a_context_encoder_its_windows_start_state(agent):
    """With a model whose encoder takes each window's start state and known parameters
    (``highway_eb_closed_loop``), the agents' beliefs are that encoder's posterior of the
    observation's window, ``before`` and known parameters."""
    import torch
    from bayes_inverse.envs.observation import ObservationLayout
    from bayes_inverse.inference import load_pretrained
    from bayes_inverse.inference.belief import Belief

    model = load_pretrained("highway_eb_closed_loop")
    assert model.config.encoder_context
    env = BayesInverseVectorEnv(num_envs=2, scenario="highway", oracle=True)
    a = make(agent, env.scenario, model=model, seed=0)
    obs, info = env.reset(seed=1)
    a.reset(obs, info)
    for _ in range(env.scenario.window + 2):
        u = a.act(obs, info)
        assert np.isfinite(u).all()
        last = obs
        obs, rew, term, trunc, info = env.step(u)
    layout = ObservationLayout.of(env.scenario)
    p = layout.split(torch.as_tensor(last))
    known = layout.known_parameters(torch.as_tensor(last), env.scenario.game.param_dim)
    with torch.no_grad():
        want = model.encode_mixture(p["window"].float(), p["before"], known)
        moved = p["before"].clone()
        moved[:, 0] += 10.0  # another gap behind the robot: another posterior
        other = model.encode_mixture(p["window"].float(), moved, known)
    assert not torch.allclose(want[1], other[1])
    samples = a.samples(a.parse(last))  # the agent's draws for that observation, (2, 1000, 1)
    se = samples.std(1) / samples.shape[1] ** 0.5  # the standard error of their mean

    def exact_mean(log_w, mu, std):  # E[decode(z)] under the mixture, by Gauss-Hermite quadrature (1-D latent)
        nodes, weights = np.polynomial.hermite_e.hermegauss(60)
        z = mu[..., None] + std[..., None] * torch.as_tensor(nodes, dtype=mu.dtype)  # (B, K, 1, Q)
        vals = model.decode(z.unsqueeze(-1)).squeeze(-1).double()  # (B, K, 1, Q)
        per = (vals * torch.as_tensor(weights / weights.sum())).sum(-1)  # (B, K, 1)
        return (log_w.exp()[..., None].double() * per).sum(1)  # (B, 1)

    assert ((samples.mean(1) - exact_mean(*want)).abs() < 4 * se).all()
    with pytest.raises(ValueError, match="encoder_context"):
        Belief(model, 10).posterior_samples(p["window"])


def test_registry():
    assert set(AGENTS) <= set(available())
    with pytest.raises(ValueError, match="unknown agent"):
        make("no-such-agent", None)
    with pytest.raises(ValueError, match="registered already"):
        register_policy("GT", lambda o: o)


def test_custom_callable_policy_is_a_batched_agent():
    env = BayesInverseVectorEnv(num_envs=3, scenario="highway")
    register_policy("brake-test", lambda obs: np.array([-1.0]))
    try:
        agent = make("brake-test", env.scenario)
        assert isinstance(agent, CallableAgent)
        obs, info = env.reset(seed=0)
        agent.reset(obs, info)
        u = agent.act(obs, info)
        np.testing.assert_array_equal(u, -np.ones((3, 1), dtype=np.float32))
        bad = CallableAgent(env.scenario, lambda obs: np.zeros(2))
        with pytest.raises(ValueError, match=r"shape \(2,\), expected \(1,\)"):
            bad.act(obs, info)
    finally:
        unregister("brake-test")


def test_gt_agent_reproduces_the_ground_truth_episode():
    """The oracle plays the humans' game with the true parameters: its trajectory is the GT one."""
    from bayes_inverse.envs import BatchedSimulation

    env = BayesInverseVectorEnv(num_envs=2, scenario="intersection", oracle=True)
    obs, info = env.reset(seed=4)
    agent = make("GT", env.scenario)
    agent.reset(obs, info)
    for _ in range(20):
        obs, *_rest, info = env.step(agent.act(obs, info))
    sim = BatchedSimulation(env.scenario, 2, external=())
    sim.reset(np.random.default_rng(0), x0=env.sim.states[:, 0].numpy(), theta=env.sim.theta.numpy())
    for _ in range(20):
        sim.step({})
    # exact states in the observation: the same trajectory up to the solver tolerance (was 2e-4 with float32)
    np.testing.assert_allclose(env.sim.states[:, :21].numpy(), sim.states[:, :21].numpy(), atol=1e-6)


def test_a_planner_used_before_reset_says_so_and_the_bases_are_abstract():
    from bayes_inverse.agents.base import Agent
    from bayes_inverse.agents.planners import GamePlanner

    env = BayesInverseVectorEnv(num_envs=2, scenario="intersection", oracle=True)
    obs, info = env.reset(seed=0)
    for _ in range(env.scenario.window):  # past the GT warm-up, where the prior sample is drawn
        obs, *_, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    agent = make("St-BP", env.scenario, seed=0)
    with pytest.raises(RuntimeError, match=r"call reset\(obs, info\) before act"):
        agent.act(obs, info)
    with pytest.raises(TypeError, match="abstract"):
        Agent(env.scenario)
    with pytest.raises(TypeError, match="abstract"):
        GamePlanner(env.scenario)


@pytest.mark.parametrize("agent", ["B-PinE", "B-MAP", "BP-MLE", "St-BP"])
def test_the_vae_agents_take_the_empirical_bayes_model(agent):
    """``highway_eb`` (mixture prior, identity decoder) plugs into every agent that samples a VAE."""
    from bayes_inverse.inference import load_pretrained

    env = BayesInverseVectorEnv(num_envs=2, scenario="highway", oracle=True)
    model = load_pretrained("highway_eb", env.scenario)
    assert model.config.latent_prior == "mixture"
    a = make(agent, env.scenario, seed=0, model=model)
    obs, info = env.reset(seed=1)
    a.reset(obs, info)
    for _ in range(env.scenario.window + 2):
        u = a.act(obs, info)
        assert u.shape == env.action_space.shape and np.isfinite(u).all()
        obs, rew, term, trunc, info = env.step(u)


def test_agents_read_the_truth_only_where_they_say_so():
    """GT (always) and the planners with the GT warm-up (first window) need the oracle channel
    and say so when it is missing; B-PinE and plain policies never read it."""
    from bayes_inverse.agents import oracle_use

    assert oracle_use("GT") == "always" and oracle_use("B-PinE") is None and oracle_use("B-Cont") is None
    assert {oracle_use(a) for a in ("B-MAP", "R-MLE", "BP-MLE", "St-BP", "R-MLE-ref", "BP-MLE-ref")} == {"first window"}
    assert oracle_use("PPO") is None
    env = BayesInverseVectorEnv(num_envs=2, scenario="highway")  # no oracle channel
    obs, info = env.reset(seed=0)
    gt = make("GT", env.scenario)
    gt.reset(obs, info)
    with pytest.raises(ValueError, match="oracle=True"):
        gt.act(obs, info)
    pine = make("B-PinE", env.scenario, seed=0)
    pine.reset(obs, info)
    for _ in range(3):
        obs, *_, info = env.step(pine.act(obs, info))
    register_policy("peek-test", lambda o, i: np.zeros(1), pass_info=True)
    try:
        assert oracle_use("peek-test") is None
    finally:
        unregister("peek-test")
    from bayes_inverse.agents import register

    with pytest.raises(ValueError, match="oracle_use"):
        register("bad-test", lambda sc, **kw: None, oracle_use="sometimes")
