"""Evaluation profiles: the default one changes nothing, the original one configures the
scenario, the environment and the agents as the original code's evaluation script did."""
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from bayes_inverse.agents import make
from bayes_inverse.envs import BatchedSimulation, make_scenario
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv
from bayes_inverse.evaluation import study
from bayes_inverse.evaluation.harness import TrialSpec, load_records, run_trials
from bayes_inverse.evaluation.profiles import PROFILES, EvalProfile, get_profile
from bayes_inverse.inference.mle import DEFAULT_SOLVER, MLEConfig, MLEstimator
from bayes_inverse.inference.observation_model import predict_window
from bayes_inverse.solver import SolverOptions

ORIGINAL = get_profile("original")


def strip(rs):
    return [{k: v for k, v in r.items() if k != "seconds_per_trial"} for r in rs]


def test_registry_and_json_round_trip():
    assert sorted(PROFILES) == ["bounded-vae", "closed-loop-eb", "default", "empirical-bayes", "original"]
    for p in PROFILES.values():
        assert EvalProfile.from_dict(json.loads(p.to_json())) == p
    assert get_profile("default").is_default and get_profile("default").agent_kwargs("intersection") == {}
    from bayes_inverse.agents import PlannerSettings

    assert ORIGINAL.agent_kwargs("intersection") == {"settings": PlannerSettings(
        model="intersection", model_scenario=(("road_width", 0.6),), gt_on_failure="unconverged_plan",
        robot_on_failure="max_deceleration", warm_start_shift=0, mle=ORIGINAL.mle, mle_solver=ORIGINAL.mle_solver,
        mle_prediction_horizon=0)}
    with pytest.raises(ValueError, match="unknown profile"):
        get_profile("nope")
    with pytest.raises(ValueError, match="human_on_failure"):
        EvalProfile("bad", human_on_failure="swerve")
    for bad in ("{road}", 3, "{scenario"):
        with pytest.raises(ValueError, match="model_checkpoint"):
            EvalProfile("bad", model_checkpoint=bad)
    for bad in ("intersection", ["ab"], {"highway": "hw"}, (("intersection", 3),), (("intersection", ""),),
                (("a", "x"), ("a", "y")), (("a", "x", "y"),)):
        with pytest.raises(ValueError, match="model_checkpoints"):
            EvalProfile("bad", model_checkpoints=bad)
    with pytest.raises(ValueError, match="does not apply to"):  # a misspelt scenario would never be used
        EvalProfile("bad", scenarios=("intersection",), model_checkpoints=(("intersecton", "x"),))


def test_a_scenarios_own_checkpoint_overrides_the_profiles_pattern():
    prof = EvalProfile("p", model_checkpoint="{scenario}_eb", model_checkpoints=[["intersection", "intersection_x"]])
    assert prof.model_checkpoints == (("intersection", "intersection_x"),)
    assert prof.model_name(make_scenario("intersection")) == "intersection_x"
    assert prof.model_name(make_scenario("highway")) == "highway_eb"
    assert EvalProfile.from_dict(json.loads(prof.to_json())) == prof
    assert not prof.is_default and EvalProfile("q", model_checkpoints=()).is_default
    both = [("merge", "m"), ("highway", "h")]
    assert EvalProfile("r", model_checkpoints=both) == EvalProfile("r", model_checkpoints=both[::-1])


def test_bounded_vae_profile_loads_its_checkpoint_for_every_vae_agent():
    from bayes_inverse.agents import make
    from bayes_inverse.inference import load_pretrained

    prof = get_profile("bounded-vae")
    sc = prof.scenario("intersection")
    assert prof.model_name(sc) == "intersection_bounded" and get_profile("default").model_name(sc) == "intersection"
    want = load_pretrained("intersection_bounded").decoder[-1].bias
    plain = load_pretrained("intersection").decoder[-1].bias
    assert not torch.equal(want, plain)
    for name in ("B-PinE", "B-MAP", "St-BP", "BP-MLE"):
        agent = make(name, sc, **prof.agent_kwargs(sc.name))
        torch.testing.assert_close(agent.belief.model.decoder[-1].bias, want, atol=0, rtol=0)
        default = make(name, sc)
        torch.testing.assert_close(default.belief.model.decoder[-1].bias, plain, atol=0, rtol=0)
    with pytest.raises(ValueError, match="applies to the scenarios"):
        prof.scenario("highway")


@pytest.mark.parametrize("profile,scenario,checkpoint", [
    ("empirical-bayes", "highway", "highway_eb"), ("empirical-bayes", "intersection", "intersection_eb"),
    ("closed-loop-eb", "highway", "highway_eb_closed_loop"),
    ("closed-loop-eb", "intersection", "intersection_eb_closed_loop_from_box"),
    ("closed-loop-eb", "intersection4", "intersection4_eb_closed_loop")])
def test_empirical_bayes_profiles_load_their_checkpoint(scenario, profile, checkpoint):
    from bayes_inverse.agents import make
    from bayes_inverse.inference import load_pretrained

    prof = get_profile(profile)
    sc = prof.scenario(scenario)
    assert prof.model_name(sc) == checkpoint
    eb = load_pretrained(checkpoint)
    assert eb.config.latent_prior == "mixture" and load_pretrained(scenario).config.latent_prior == "normal"
    for name in ("B-PinE", "St-BP"):
        model = make(name, sc, **prof.agent_kwargs(sc.name)).belief.model
        assert model.config == eb.config
        for (k, a), b in zip(model.state_dict().items(), eb.state_dict().values()):
            torch.testing.assert_close(a, b, atol=0, rtol=0, msg=k)
    with pytest.raises(ValueError, match="applies to the scenarios"):
        prof.scenario("merge")


@pytest.mark.parametrize("profile,checkpoint", [("default", "highway"), ("closed-loop-eb", "highway_eb_closed_loop")])
def test_the_highway_figure_shows_the_model_the_profiles_agents_load(profile, checkpoint, tmp_path, monkeypatch):
    from bayes_inverse.evaluation import figures
    from bayes_inverse.inference import load_pretrained

    seen = []
    monkeypatch.setattr(figures, "highway_study", lambda model, data, path, seed=0: seen.append(model) or path)
    monkeypatch.setattr("bayes_inverse.envs.datasets.generate_dataset", lambda *a, **k: (None, None))
    cfg = study.EvalConfig("highway", ("St-BP",), trials=2, seed=1, chunk_size=2, profile=profile)
    study._highway_study(cfg, get_profile(profile).scenario("highway"), tmp_path, tmp_path, None)
    want = load_pretrained(checkpoint)
    for (k, a), b in zip(seen[0].state_dict().items(), want.state_dict().values()):
        torch.testing.assert_close(a, b, atol=0, rtol=0, msg=k)


def test_default_profile_gives_the_records_of_a_run_without_one(cli, tmp_path, capsys):
    common = ["--scenario", "highway", "--agents", "St-BP", "--trials", "2", "--chunk-size", "2", "--seed", "3",
              "--no-figures", "--quiet"]
    cli.main(common + ["--out", str(tmp_path / "plain")])
    cli.main(common + ["--profile", "default", "--out", str(tmp_path / "default")])
    capsys.readouterr()
    for run in ("plain", "default"):
        assert json.loads((tmp_path / run / "config.json").read_text())["profile"] == "default"
    for agent in ("GT", "St-BP"):
        a, b = load_records(tmp_path / "plain" / agent), load_records(tmp_path / "default" / agent)
        assert len(a) == 2 and strip(a) == strip(b)


def test_a_run_folder_records_its_agents_model_and_refuses_another(tmp_path):
    from bayes_inverse.inference.checkpoints import SHIPPED, file_sha256

    cfg = study.EvalConfig("highway", ("GT",), trials=2, seed=1, chunk_size=2, figures=False, profile="closed-loop-eb")
    study.run_study(cfg, tmp_path / "run", progress=False)
    model = json.loads((tmp_path / "run" / "model.json").read_text())
    assert model == {"checkpoint": "highway_eb_closed_loop", "sha256": file_sha256(SHIPPED / "highway_eb_closed_loop.pt")}
    study.run_study(cfg, tmp_path / "run", progress=False)  # resumed with the same model
    # a run whose agents loaded another build of the checkpoint (as after a shipped model changed)
    (tmp_path / "run" / "model.json").write_text(json.dumps({**model, "sha256": "0" * 64}))
    before = {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir() if p.is_file()}
    with pytest.raises(ValueError, match="agents loaded the model"):
        study.run_study(cfg, tmp_path / "run", progress=False)
    assert {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir() if p.is_file()} == before
    assert study.agents_model(study.EvalConfig("intersection", ("GT",), profile="closed-loop-eb"))["checkpoint"] \
        == "intersection_eb_closed_loop_from_box"
    # a folder with trials from before run folders recorded their model: refused, and told how to adopt it
    (tmp_path / "run" / "model.json").unlink()
    with pytest.raises(study.RunFolderMismatch, match="did not record the model"):
        study.run_study(cfg, tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "model.json").exists()
    (tmp_path / "run" / "model.json").write_text(json.dumps(model))  # as the error says
    study.run_study(cfg, tmp_path / "run", progress=False)


def test_the_cli_reports_a_run_folder_of_another_model_without_a_traceback(cli, tmp_path, capsys):
    args = ["--scenario", "highway", "--agents", "GT", "--trials", "2", "--chunk-size", "2", "--profile", "closed-loop-eb",
            "--no-figures", "--quiet", "--out", str(tmp_path / "run")]
    cli.main(args)
    model = json.loads((tmp_path / "run" / "model.json").read_text())
    (tmp_path / "run" / "model.json").write_text(json.dumps({**model, "checkpoint": "highway_eb"}))
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        cli.main(["--resume", str(tmp_path / "run")])
    assert e.value.code == 1 and "agents loaded the model" in capsys.readouterr().err


def test_original_scenario_is_the_045_road_with_the_model_of_the_06_one():
    sc = ORIGINAL.scenario("intersection")
    assert sc.settings.game.geometry.road_width == 0.45
    assert sc.config() == make_scenario("intersection", road_width=0.45).config() != make_scenario("intersection").config()
    np.testing.assert_allclose(sc.hidden_low, [-(0.225 - 0.08), -0.45])
    np.testing.assert_allclose(sc.hidden_high, [0.45, -0.08])
    x0 = sc.sample_initial_states(np.random.default_rng(0), 3)
    np.testing.assert_allclose(x0[:, 0], 0.45 / 4)
    mean_left = sc.sample_goals(np.random.default_rng(0), 4000, modes=np.zeros(4000, dtype=np.int64))[0].mean(0)
    np.testing.assert_allclose(mean_left, [1.5 * 0.225, -0.5 * 0.225], atol=2e-3)
    assert ORIGINAL.model_scenario(sc).settings.game.geometry.road_width == 0.6
    agent = make("B-MAP", sc, **ORIGINAL.agent_kwargs(sc.name))  # loading the 0.6 checkpoint for the 0.45 scenario
    assert agent.scenario is sc and agent.model.scenario.settings.game.geometry.road_width == 0.6
    with pytest.raises(ValueError, match="different configuration"):
        make("B-MAP", sc)  # without the profile the 0.45 scenario has no checkpoint of its own
    env = BayesInverseVectorEnv(2, scenario=sc, oracle=True, **ORIGINAL.env_kwargs())
    assert env.scenario is sc and env.sim.human_on_failure == "unconverged_plan" and env.sim.warm_start_shift == 0
    with pytest.raises(ValueError, match="applies to the scenarios"):
        TrialSpec("highway", "GT", 1, profile="original")


def test_original_mle_observes_both_players_in_the_bare_game():
    sc = ORIGINAL.scenario("intersection")
    for name in ("R-MLE", "BP-MLE"):
        agent = make(name, sc, **ORIGINAL.agent_kwargs(sc.name))
        mle = agent.mle
        assert mle.prediction_horizon == 0 and mle.game is sc.game and mle.game.horizon == 15
        assert mle.config.observe == "positions_headings" and mle.config.start_state_lr == 1e-3
        assert mle.solver_options.retry and mle.solver_options.tol == 1e-6
    x = torch.arange(8.0)[None]
    assert mle.observe(x).tolist() == [[0.0, 1.0, 3.0, 4.0, 5.0, 7.0]]  # (px, py, th) of robot and human
    default = make("R-MLE", make_scenario("intersection"))
    assert default.mle.config == MLEConfig() and default.mle.solver_options == DEFAULT_SOLVER
    assert default.mle.prediction_horizon == 20  # the VAE's, as before profiles


def _window(sc, mle, before, truth):
    with torch.no_grad():
        pred, _ = predict_window(sc, sc.hidden(truth), before, truth, features=mle.observe)
    return pred + 0.01 * torch.randn(pred.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)


BEFORE = torch.tensor([[0.1125, -0.6, 0.1, math.pi / 2, 0.2, -0.1, 0.1, 0.0],
                       [0.1125, -0.3, 0.1, math.pi / 2, -0.1, 0.2, 0.1, -math.pi / 2]], dtype=torch.float64)
TRUTH = torch.tensor([[0.1125, 0.5, 0.33, -0.11], [0.1125, 0.5, -0.11, -0.33]], dtype=torch.float64)


def test_original_mle_steps_the_whole_goal_and_the_human_start_state_and_stops_after_failed_solves():
    sc = ORIGINAL.scenario("intersection")
    cfg = MLEConfig(**dict(ORIGINAL.mle))
    mle = MLEstimator(sc, cfg, DEFAULT_SOLVER.replace(**dict(ORIGINAL.mle_solver)))
    window = _window(sc, mle, BEFORE, TRUTH)
    known = sc.known_parameters(TRUTH)
    start = sc.hidden(TRUTH) + torch.tensor([[-0.05, 0.04], [0.04, 0.05]], dtype=torch.float64)
    est, loss, sol, plan_known = mle.update(start, window, BEFORE, known, with_known=True)
    assert est.shape == (2, 2) and torch.isfinite(loss).all() and sol.converged.all()
    # the robot's own goal took the last step too (hidden entries untouched)
    assert (plan_known[:, :2] != known[:, :2]).any() and (plan_known[:, 2:] == 0).all()
    # estimating the start state changes the fit: the same steps without it end elsewhere
    plain = MLEstimator(sc, MLEConfig(**{**dict(ORIGINAL.mle), "start_state_lr": 0.0}), mle.solver_options)
    assert not torch.allclose(plain.update(start, window, BEFORE, known)[0], est)
    # every inner solve fails: 3 steps (with the unconverged gradients), then the 4th failure stops it
    failing = SolverOptions(max_iter=1, retry=False)
    stuck = MLEstimator(sc, cfg, failing)
    ten, _, sol10 = stuck.update(start, window, BEFORE, known)
    three, _, _ = MLEstimator(sc, MLEConfig(**{**dict(ORIGINAL.mle), "max_failed_solves": 0}), failing).update(
        start, window, BEFORE, known, steps=3)
    assert not sol10.converged.any()
    torch.testing.assert_close(ten, torch.maximum(torch.minimum(three, stuck.high), stuck.low))
    assert not torch.equal(ten, stuck.clamp(start))  # the unconverged gradients were used


def test_original_mle_clamps_before_each_step_and_returns_the_last_step_unclamped():
    sc = ORIGINAL.scenario("intersection")
    big = {"lr": 50.0, "stop_below": 0.0, "start_state_lr": 0.0, "step_known": False}
    before = MLEstimator(sc, MLEConfig(**{**dict(ORIGINAL.mle), **big}), DEFAULT_SOLVER)
    after = MLEstimator(sc, MLEConfig(**{**big, "method": "gradient", "observe": "positions_headings"}), DEFAULT_SOLVER)
    window = _window(sc, before, BEFORE, TRUTH)
    known = sc.known_parameters(TRUTH)
    start = sc.hidden(TRUTH)
    e_before = before.update(start, window, BEFORE, known, steps=1)[0]
    e_after = after.update(start, window, BEFORE, known, steps=1)[0]
    torch.testing.assert_close(after.clamp(e_before), e_after)
    assert not torch.equal(before.clamp(e_before), e_before)  # a step of 50 leaves the box


def test_original_human_follows_its_unconverged_plan_when_its_solve_fails():
    sc = ORIGINAL.scenario("intersection")
    x0 = sc.sample_initial_states(np.random.default_rng(0), 2)
    x0[:, 6] = 0.15  # the human is moving
    out = {}
    for policy in ("brake", "unconverged_plan"):
        sim = BatchedSimulation(sc, 2, solver_options=SolverOptions(max_iter=1, retry=False), human_on_failure=policy)
        sim.reset(np.random.default_rng(0), x0=x0)
        sim.step({0: np.zeros((2, 2))})
        assert sim.fallbacks.tolist() == [1, 1]  # a failed solve is counted whatever the human does
        out[policy] = (sim.controls[:, 0, 2:], sim.last_solution)
    torch.testing.assert_close(out["brake"][0], torch.tensor([[-0.12, 0.0], [-0.12, 0.0]], dtype=torch.float64))
    plan = out["unconverged_plan"][1].controls[:, 0, 2:]
    assert not out["unconverged_plan"][1].converged.any()
    torch.testing.assert_close(out["unconverged_plan"][0], plan.clamp(torch.tensor([-0.12, -math.pi / 4]),
                                                                     torch.tensor([0.12, math.pi / 4])))
    assert not torch.allclose(out["unconverged_plan"][0], out["brake"][0])


def test_robot_brakes_fully_or_follows_the_gt_plan_under_the_original_profile():
    sc = ORIGINAL.scenario("intersection")
    x = torch.zeros(2, 8, dtype=torch.float64)
    x[:, 2] = torch.tensor([0.005, 0.0])
    agent = make("R-MLE", sc, **ORIGINAL.agent_kwargs(sc.name))
    u = torch.tensor([[0.5, 0.1], [0.01, 0.02]], dtype=torch.float64)
    ok = torch.tensor([False, False])
    braked, fb = agent._apply(x, u, ok)
    np.testing.assert_allclose(braked, [[-0.12, 0.0], [-0.12, 0.0]])  # full deceleration, even at standstill
    followed, _ = agent._apply(x, u, ok, "unconverged_plan")
    np.testing.assert_allclose(followed, u.numpy(), rtol=1e-6)
    assert fb.tolist() == [True, True]
    default = make("R-MLE", make_scenario("intersection"))
    np.testing.assert_allclose(default._apply(x, u, ok)[0], [[-0.05, 0.0], [0.0, 0.0]], atol=1e-7)


def test_harness_builds_env_and_agent_from_the_profile(tmp_path):
    recs = run_trials(TrialSpec("intersection", "GT", trials=1, seed=1, profile="original"), tmp_path, progress=False)
    assert recs[0]["initial_state"][0] == pytest.approx(0.45 / 4)
    assert recs[0]["hidden_parameters"][0] <= 0.45


def _stored(tmp_path, **kw) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    cfg = study.EvalConfig(**{"scenario": "intersection", "agents": ("GT",), "trials": 2, "seed": 0, "chunk_size": 2, **kw})
    (run / "config.json").write_text(json.dumps(study._jsonable(cfg)))
    return run


def test_profile_round_trips_through_config_json_and_a_conflicting_resume_is_refused(cli, tmp_path, capsys, monkeypatch):
    cfg = study.EvalConfig("intersection", ("GT",), trials=2, chunk_size=2, profile="original")
    assert study.config_from_json(json.loads(json.dumps(study._jsonable(cfg)))) == cfg
    run = _stored(tmp_path, profile="original")
    with pytest.raises(SystemExit) as e:
        cli.main(["--resume", str(run), "--profile", "default"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--profile default" in err and "--profile original" in err, err
    assert sorted(p.name for p in run.iterdir()) == ["config.json"]
    seen = []

    def interrupted(cfg, out, progress=True, workers=None):
        seen.append(cfg)
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "run_study", interrupted)
    with pytest.raises(SystemExit):
        cli.main(["--resume", str(run), "--quiet"])  # no --profile: the stored one
    with pytest.raises(SystemExit):
        cli.main(["--resume", str(run), "--profile", "original", "--quiet"])  # the same one: fine
    assert [c.profile for c in seen] == ["original", "original"]
    # a run folder of before profiles is a default-profile run
    old = tmp_path / "old"
    old.mkdir()
    d = study._jsonable(study.EvalConfig("intersection", ("GT",), trials=2, chunk_size=2))
    d.pop("profile")
    (old / "config.json").write_text(json.dumps(d))
    with pytest.raises(SystemExit) as e:
        cli.main(["--resume", str(old), "--profile", "original"])
    assert e.value.code == 2
    with pytest.raises(ValueError, match="applies to the scenarios"):
        study.check_config(study.EvalConfig("highway", ("GT",), profile="original"))
    with pytest.raises(ValueError, match="unknown profile"):
        study.check_config(study.EvalConfig("intersection", ("GT",), profile="nope"))
