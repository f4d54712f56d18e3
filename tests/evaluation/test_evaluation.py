
import numpy as np
import pytest
from bayes_inverse.agents import register_policy, unregister
from bayes_inverse.envs import make_scenario
from bayes_inverse.evaluation import analysis, tables
from bayes_inverse.evaluation import study as evaluate
from bayes_inverse.evaluation.harness import TrialSpec, load_records, run_trials


def _straight_line(p0, p1, n=30):
    return np.linspace(p0, p1, n)


def test_settings_and_threshold_on_hand_made_trajectories():
    sc = make_scenario("intersection")
    N, S = 3, 30
    states = np.zeros((N, S, 8))
    # trial 0: the human crosses into the robot's lane early, the robot is late: S1
    states[0, :, 4:6] = _straight_line([-0.08, 0.8], [0.45, -0.15], S)
    states[0, :, 0:2] = _straight_line([0.15, -0.9], [0.15, -0.2], S)
    # trial 1: the robot is past the turn before the human crosses: S2
    states[1, :, 4:6] = np.concatenate((np.tile([-0.08, 0.8], (20, 1)), _straight_line([-0.08, 0.0], [0.45, -0.15], 10)))
    states[1, :, 0:2] = _straight_line([0.15, -0.5], [0.15, 0.5], S)
    # trial 2: straight
    states[2, :, 4:6] = _straight_line([-0.08, 0.8], [-0.15, -0.45], S)
    labels = sc.trial_settings(states, np.array([0, 0, 1]))
    assert labels.tolist() == ["S1", "S2", "S3"]
    recs = {"GT": [{"trial": t, "min_distance": d, "robot_cost": 1.0, "robot_fallback_steps": 0} for t, d in enumerate([0.3, 0.2, 0.5])],
            "X": [{"trial": t, "min_distance": d, "robot_cost": c, "robot_fallback_steps": 0} for t, d, c in ((0, 0.1, 3.0), (1, 0.25, 1.5), (2, 0.19, 1.0))]}
    threshold = analysis.collision_threshold(recs["GT"])["threshold"]
    summary = analysis.summarize(recs, labels, threshold)
    assert threshold == 0.2
    assert summary["X"]["S1"]["collision_rate_percent"] == 100.0 and summary["X"]["S2"]["collision_rate_percent"] == 0.0
    assert summary["X"]["S3"]["collision_rate_percent"] == 100.0
    assert summary["X"]["all"]["cost_minus_gt_mean"] == pytest.approx((2.0 + 0.5 + 0.0) / 3)
    assert "| X | S1 | 1 | 100.00 |" in tables.table_markdown(summary, threshold, "intersection")


def test_a_noisy_trial_sees_its_own_noise_whatever_its_chunk(tmp_path):
    """With observation noise each trial draws from a stream of its own: chunk sizes 2 and 3 give
    the same records, and the noise reaches the agent (a policy that follows the human's
    observed speed)."""
    strip = lambda rs: [{k: v for k, v in r.items() if k not in ("seconds_per_trial", "chunk")} for r in rs]  # noqa: E731
    register_policy("follow-test", lambda obs: np.clip([0.5 * (obs[3] - obs[1])], -3.0, 3.0))
    try:
        noise = (0.0, 1.0)  # robot.v (the robot's own, exact), human.v
        runs = [run_trials(TrialSpec("highway", "follow-test", trials=3, seed=2, chunk_size=c, observation_noise=n),
                           tmp_path / str(k), progress=False) for k, (c, n) in enumerate(((2, noise), (3, noise), (3, ())))]
    finally:
        unregister("follow-test")
    a, b, exact = (strip(r) for r in runs)
    for ra, rb in zip(a, b):
        for key in ra:
            if not isinstance(ra[key], str):
                np.testing.assert_allclose(ra[key], rb[key], atol=1e-6, rtol=0, err_msg=key)
    assert all(abs(ra["robot_cost"] - re["robot_cost"]) > 1e-3 for ra, re in zip(a, exact))
    assert [r["initial_state"] for r in a] == [r["initial_state"] for r in exact]


def test_collision_threshold_leaves_out_gt_trials_whose_solve_failed():
    recs = [{"min_distance": d, "robot_fallback_steps": f, "human_fallback_steps": h}
            for d, f, h in ((0.30, 0, 0), (0.05, 2, 2), (0.20, 0, 0), (0.10, 0, 1))]
    thr = analysis.collision_threshold(recs)
    assert thr == {"threshold": 0.20, "all_trials": 0.05, "excluded": 2}
    every_one_failed = [dict(r, robot_fallback_steps=1) for r in recs]
    assert analysis.collision_threshold(every_one_failed)["threshold"] == 0.05
    with pytest.raises(ValueError, match="GT records"):
        analysis.collision_threshold([])


def test_resume_gives_the_records_of_an_uninterrupted_run(tmp_path):
    spec = TrialSpec("highway", "GT", trials=6, seed=3, chunk_size=3)
    full = run_trials(spec, tmp_path / "a", progress=False)
    # interrupted after the first chunk: the second chunk's files are missing
    run_trials(TrialSpec("highway", "GT", trials=3, seed=3, chunk_size=3), tmp_path / "b", progress=False)
    resumed = run_trials(spec, tmp_path / "b", progress=False)
    strip = lambda rs: [{k: v for k, v in r.items() if k != "seconds_per_trial"} for r in rs]  # noqa: E731
    assert strip(resumed) == strip(full) and len(full) == 6
    # a chunk whose trajectories were lost is run again and its records are not duplicated
    (tmp_path / "b" / "GT" / "chunk_1.npz").unlink()
    again = run_trials(spec, tmp_path / "b", progress=False)
    assert strip(again) == strip(full)


def test_a_trial_does_not_depend_on_the_chunk_it_runs_in(tmp_path):
    """Trial i has its own seeds and the solves are batch-independent: chunk sizes 2 and 3
    give the same records (St-BP: the agent draws from its random stream)."""
    strip = lambda rs: [{k: v for k, v in r.items() if k not in ("seconds_per_trial", "chunk")} for r in rs]  # noqa: E731
    a = run_trials(TrialSpec("highway", "St-BP", trials=6, seed=2, chunk_size=2), tmp_path / "a", progress=False)
    b = run_trials(TrialSpec("highway", "St-BP", trials=6, seed=2, chunk_size=3), tmp_path / "b", progress=False)
    assert len(a) == 6
    for ra, rb in zip(strip(a), strip(b)):
        assert ra.keys() == rb.keys()
        for key in ra:
            if isinstance(ra[key], str):
                assert ra[key] == rb[key]
            else:
                np.testing.assert_allclose(ra[key], rb[key], atol=1e-6, rtol=0, err_msg=key)


def test_tiny_study_writes_tables_and_figures_and_evaluates_a_custom_agent(tmp_path):
    register_policy("coast-test", lambda obs: np.zeros(2))
    try:
        cfg = evaluate.EvalConfig("intersection", ("coast-test", "R-MLE"), trials=3, seed=1, chunk_size=3, figures=True)
        result = evaluate.run_study(cfg, tmp_path / "run", progress=False)
    finally:
        unregister("coast-test")
    out = tmp_path / "run"
    assert (out / "summary.md").exists() and (out / "summary.csv").exists()
    assert {"GT", "coast-test", "R-MLE"} <= set(result["summary"])
    assert len(load_records(out / "coast-test")) == 3
    for f in ("boxplots.png", "qualitative.png", "mle_landscape.png"):
        assert (out / "figures" / f).exists(), f
    with pytest.raises(ValueError, match="another configuration"):
        evaluate.run_study(evaluate.EvalConfig("intersection", ("GT",), trials=4), out, progress=False)


def test_ray_backend_gives_the_records_of_a_local_run(tmp_path):
    ray = pytest.importorskip("ray")  # the optional 'ray' extra
    spec = TrialSpec("highway", "GT", trials=4, seed=5, chunk_size=2)
    local = run_trials(spec, tmp_path / "local", progress=False)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        remote = run_trials(spec, tmp_path / "ray", backend="ray", progress=False)
    finally:
        ray.shutdown()
    strip = lambda rs: [{k: v for k, v in r.items() if k != "seconds_per_trial"} for r in rs]  # noqa: E731
    assert strip(sorted(remote, key=lambda r: r["trial"])) == strip(local)


def test_process_backend_gives_the_records_of_a_local_run(tmp_path):
    spec = TrialSpec("highway", "GT", trials=6, seed=5, chunk_size=2)
    local = run_trials(spec, tmp_path / "local", progress=False)
    spread = run_trials(spec, tmp_path / "processes", backend="processes", progress=False, workers=2)
    strip = lambda rs: [{k: v for k, v in r.items() if k != "seconds_per_trial"} for r in rs]  # noqa: E731
    assert strip(spread) == strip(local)
    for k in range(3):  # the trajectories too
        with np.load(tmp_path / "local" / "GT" / f"chunk_{k}.npz") as a, np.load(tmp_path / "processes" / "GT" / f"chunk_{k}.npz") as b:
            assert a.files == b.files and all(np.array_equal(a[f], b[f]) for f in a.files)
    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        run_trials(spec, tmp_path / "bad", backend="processes", progress=False, workers=0)
    with pytest.raises(ValueError, match="backend must be one of"):
        run_trials(spec, tmp_path / "bad", backend="threads", progress=False)


def test_the_harness_gives_the_truth_only_to_agents_that_declare_it(tmp_path):
    """A policy that is passed the info never sees the oracle channel; GT, which declares it,
    runs; the summary names the agents that read it."""
    seen = []

    def peek(obs, info):
        seen.append(set(info))
        return np.zeros(1)

    register_policy("peek-test", peek, pass_info=True)
    try:
        run_trials(TrialSpec("highway", "peek-test", trials=2, seed=1, chunk_size=2), tmp_path / "a", progress=False)
        run_trials(TrialSpec("highway", "GT", trials=2, seed=1, chunk_size=2), tmp_path / "a", progress=False)
    finally:
        unregister("peek-test")
    assert seen and not any("oracle" in keys or "true_parameters" in keys for keys in seen)
    from bayes_inverse.evaluation.tables import oracle_note

    note = oracle_note({"GT": "always", "R-MLE": "first window", "B-PinE": None})
    assert "GT at every step" in note and "R-MLE in the first window" in note and "B-PinE" not in note
    assert oracle_note({"B-PinE": None}) is None
