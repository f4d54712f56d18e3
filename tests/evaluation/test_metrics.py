"""The study's paired, contact, threshold and settling metrics on hand-made records."""
import csv
import itertools
import json

import numpy as np
import pytest
from bayes_inverse.envs import make_scenario
from bayes_inverse.evaluation import analysis
from bayes_inverse.evaluation import study as evaluate

GT_D = [0.30, 0.20, 0.50, 0.25, 0.40, 0.35, 0.22, 0.28, 0.45, 0.33]
DELTAS = [-0.03, -0.025, -0.015, -0.012, -0.005, 0.0, 0.001, 0.002, 0.01, 0.02]


def _records(gt_d, deltas, costs=None):
    costs = costs if costs is not None else [0.0] * len(gt_d)
    return {"GT": [{"trial": t, "min_distance": d, "robot_cost": 1.0, "robot_fallback_steps": 0} for t, d in enumerate(gt_d)],
            "X": [{"trial": t, "min_distance": d + dd, "robot_cost": 1.0 + c, "robot_fallback_steps": 0}
                  for t, (d, dd, c) in enumerate(zip(gt_d, deltas, costs))]}


def test_wilson_interval_known_values():
    assert analysis.wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert analysis.wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert analysis.wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert all(np.isnan(analysis.wilson_interval(0, 0)))


def test_order_statistic_interval_of_the_median_and_p10():
    x = np.random.default_rng(0).permutation(np.arange(100.0))
    # the standard distribution-free 95 % interval of the median of 100 values: ranks 40 and 61
    assert analysis.quantile_ci(x, 0.5) == (39.0, 60.0)
    lo, hi = analysis.quantile_ci(x, 0.1)
    assert lo < 10 < hi
    assert all(np.isnan(analysis.quantile_ci(np.arange(5.0), 0.5)))  # too few values for 95 %


def test_paired_delta_d_statistics():
    recs = _records(GT_D, DELTAS, costs=[0.1] * 10)
    recs["X"].append({"trial": 10, "min_distance": 0.01, "robot_cost": 0.0, "robot_fallback_steps": 0})  # no GT trial: not paired
    row = analysis.summarize(recs, None, None)["X"]["all"]
    assert row["trials"] == 11 and row["paired_trials"] == 10
    assert row["delta_d_median"] == pytest.approx(-0.0025)
    assert row["delta_d_p10"] == pytest.approx(np.quantile(DELTAS, 0.1)) and row["delta_d_p10"] == pytest.approx(-0.0255)
    assert row["delta_d_below_minus_0.01_percent"] == pytest.approx(40.0)
    assert row["delta_d_below_minus_0.02_percent"] == pytest.approx(20.0)
    lo, hi = analysis.wilson_interval(4, 10)
    assert (row["delta_d_below_minus_0.01_ci_low"], row["delta_d_below_minus_0.01_ci_high"]) == pytest.approx((100 * lo, 100 * hi))
    assert row["cost_minus_gt_median"] == pytest.approx(0.1)
    assert "collision_rate_percent" not in row  # no threshold
    gt = analysis.summarize(recs, None, None)["GT"]["all"]
    assert gt["delta_d_median"] == 0.0 and gt["delta_d_below_minus_0.01_percent"] == 0.0


def test_contact_shares_at_the_scenario_radius():
    inter = analysis.contact_radius(make_scenario("intersection"))
    assert inter["r"] == pytest.approx(0.08)
    assert analysis.contact_radius(make_scenario("highway"))["r"] == pytest.approx(5.0)  # half the 10 m safe gap
    assert analysis.contact_radius(object()) is None
    gt_d = [0.3] * 5
    recs = _records(gt_d, [0.05 - 0.3, 0.1 - 0.3, 0.15 - 0.3, 0.2 - 0.3, 0.0])  # d = 0.05, 0.10, 0.15, 0.20, 0.30
    row = analysis.summarize(recs, None, 0.12, contact=inter)["X"]["all"]
    assert row["contact_r_percent"] == pytest.approx(20.0)  # d < 0.08
    assert row["contact_2r_percent"] == pytest.approx(60.0)  # d < 0.16
    assert row["collision_rate_percent"] == pytest.approx(40.0) and row["collisions"] == 2
    lo, hi = analysis.wilson_interval(3, 5)
    assert (row["contact_2r_ci_low"], row["contact_2r_ci_high"]) == pytest.approx((100 * lo, 100 * hi))
    assert "contact_r_percent" not in analysis.summarize(recs, None, 0.12)["X"]["all"]


def test_collision_curve_is_monotone_and_the_threshold_moves_with_the_gt_trials():
    d = np.random.default_rng(1).uniform(0.1, 0.3, 200)
    ts = np.linspace(0, 0.4, 101)
    curve = analysis.collision_curve(d, ts)
    assert (np.diff(curve) >= 0).all() and curve[0] == 0.0 and curve[-1] == 100.0
    assert analysis.collision_curve([0.1, 0.2], [0.1, 0.15, 0.21]).tolist() == [0.0, 50.0, 100.0]  # strictly below
    # the expected minimum over random n-subsets against brute force over every subset
    gt = [{"min_distance": v, "robot_fallback_steps": 0, "human_fallback_steps": 0} for v in (0.5, 0.2, 0.4, 0.1, 0.3, 0.6)]
    gt.append({"min_distance": 0.01, "robot_fallback_steps": 1, "human_fallback_steps": 0})  # excluded like the threshold
    agent = [{"min_distance": v} for v in (0.05, 0.15, 0.25, 0.35)]
    rows = analysis.threshold_vs_trials(gt, {"X": agent}, ns=range(1, 7))
    clean = [0.5, 0.2, 0.4, 0.1, 0.3, 0.6]
    for row in rows:
        subsets = list(itertools.combinations(clean, row["n"]))
        assert row["expected"] == pytest.approx(np.mean([min(s) for s in subsets]))
        assert row["rates"]["X"] == pytest.approx(np.mean([100 * np.mean(np.array([0.05, 0.15, 0.25, 0.35]) < min(s)) for s in subsets]))
        assert row["q05"] <= row["expected"] <= row["q95"]
    assert rows[0]["expected"] == pytest.approx(np.mean(clean)) and rows[-1]["expected"] == pytest.approx(0.1)
    assert (np.diff([r["expected"] for r in rows]) < 0).all()
    assert rows[-1]["expected"] == analysis.collision_threshold(gt)["threshold"]


def test_settle_step_on_hand_made_estimates():
    in_mode = np.array([[1, 1, 1, 1], [0, 0, 1, 1], [1, 0, 1, 1], [1, 1, 1, 0], [0, 0, 0, 0]], dtype=bool)
    assert analysis.settle_step(in_mode, offset=10).tolist() == [10, 12, 12, np.inf, np.inf]
    sc = make_scenario("intersection")
    left, straight = np.array([0.45, -0.15]), np.array([-0.15, -0.45])
    theta, modes = sc.sample_parameters(np.random.default_rng(0), 3, modes=np.array([0, 0, 1]))
    steps = 8  # MLE estimates on the last 5 of 8 steps (after a 3-step GT warm-up)
    seqs = [[straight, left, straight, left, left],  # settles at step 3 + 3
            [left] * 5,  # right from the first estimate: step 3
            [straight, straight, straight, left, straight]]  # true mode straight: wrong at step 3 + 3, settles at 7
    est = np.array(seqs, dtype=float)
    arrays = {"theta": theta, "trials": np.array([4, 5, 6]), "states": np.zeros((3, steps + 1, 8)), "estimates": est}
    st = analysis.settle_times(sc, {"R-MLE": arrays})["R-MLE"]
    assert st["source"] == "MLE estimate" and st["trials"].tolist() == [4, 5, 6]
    assert st["step"].tolist() == [6.0, 3.0, 7.0]
    arrays["estimates"] = est[:, ::-1].copy()  # the first trial ends wrong: never settles
    assert analysis.settle_times(sc, {"R-MLE": arrays})["R-MLE"]["step"][0] == np.inf
    # Bayesian: the heaviest belief centre, on every step
    centers = np.stack((np.broadcast_to(left, (3, steps, 2)), np.broadcast_to(straight, (3, steps, 2))), 2)
    weights = np.tile([0.3, 0.7], (3, steps, 1))  # straight heaviest ...
    weights[0, 5:] = [0.8, 0.2]  # ... until trial 0 turns to left (its true mode) at step 5
    bay = {"theta": theta, "trials": np.array([0, 1, 2]), "states": np.zeros((3, steps + 1, 8)),
           "belief_centers": centers, "belief_weights": weights}
    st = analysis.settle_times(sc, {"B-PinE": bay, "St-BP": {"theta": theta, "trials": np.arange(3)}})
    assert set(st) == {"B-PinE"} and st["B-PinE"]["source"] == "heaviest belief centre"
    assert st["B-PinE"]["step"].tolist() == [5.0, np.inf, 0.0]
    assert st["B-PinE"]["final_in_mode"].tolist() == [True, False, True]
    # the paired delta d split by the final estimate's mode: trial 1 (wrong) lost 0.03 against GT
    d = {0: 0.2, 1: 0.17, 2: 0.21}
    recs = {a: [{"trial": t, "min_distance": d[t] if a == "B-PinE" else 0.2, "robot_cost": 0.0, "robot_fallback_steps": 0}
                for t in range(3)] for a in ("GT", "B-PinE")}
    row = analysis.summarize(recs, None, None, settle=st)["B-PinE"]["all"]
    assert row["settle_trials"] == 3 and row["settle_step_median"] == 5.0
    assert row["never_settled_percent"] == pytest.approx(100 / 3)
    assert row["delta_d_median_wrong_mode"] == pytest.approx(-0.03)
    assert row["delta_d_median_right_mode"] == pytest.approx(0.005)


def test_tiny_study_writes_the_new_columns_and_figures(tmp_path, monkeypatch):
    # the MLE landscape is slow: left out here
    monkeypatch.setattr(evaluate.figures, "mle_landscape", lambda *a, **k: a[3])
    cfg = evaluate.EvalConfig("intersection", ("R-MLE",), trials=2, seed=1, chunk_size=2, figures=True)
    result = evaluate.run_study(cfg, tmp_path / "run", progress=False)
    out = tmp_path / "run"
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    fields = rows[0].keys()
    for col in ("collision_rate_percent", "paper_collision_rate_percent", "cost_minus_gt_median", "robot_fallback_steps",
                "collision_rate_ci_low", "delta_d_median", "delta_d_p10", "delta_d_below_minus_0.01_percent",
                "contact_2r_percent", "contact_r_ci_high", "settle_step_median", "never_settled_percent",
                "delta_d_median_right_mode"):
        assert col in fields, col
    mle = next(r for r in rows if r["agent"] == "R-MLE" and r["setting"] == "all")
    assert mle["settle_trials"] == "2" and mle["settle_source"] == "MLE estimate"
    md = (out / "summary.md").read_text()
    for part in ("## Setting all", "collision % [CI]", "Δd median [CI]", "d < 2r % [CI]",
                 "## Inference", "## The paper's threshold and the number of GT trials", "## Overview"):
        assert part in md, part
    for f in ("boxplots.png", "collision_curves.png", "threshold_vs_gt_trials.png"):
        assert (out / "figures" / f).exists(), f
    # the figures' data as tables: the curve is a non-decreasing rate per (setting, agent)
    with open(out / "collision_curves.csv") as f:
        curve = [r for r in csv.DictReader(f) if r["setting"] == "all" and r["agent"] == "R-MLE"]
    rates = [float(r["collision_rate_percent"]) for r in curve]
    assert len(rates) == 101 and rates == sorted(rates) and rates[0] == 0.0
    with open(out / "threshold_vs_gt_trials.csv") as f:
        by_n = list(csv.DictReader(f))
    assert by_n and "rate_percent_R-MLE" in by_n[0] and float(by_n[-1]["expected_threshold"]) > 0
    stored = json.loads((out / "result.json").read_text())  # strict JSON: no NaN / Infinity
    assert stored["contact_radius"]["r"] == pytest.approx(0.08) and stored["threshold_vs_gt_trials"][-1]["n"] >= 1
    assert result["summary"]["R-MLE"]["all"]["paired_trials"] == 2


def test_a_study_makes_its_own_scenarios_figures_only(tmp_path, monkeypatch):
    made = []
    for name in evaluate.FIGURES:
        monkeypatch.setitem(evaluate.FIGURES, name, lambda cfg, sc, out, fig_dir, settings, name=name: made.append(name) or [])
    for name in ("intersection", "highway", "intersection4"):
        assert set(make_scenario(name).study_figures) <= set(evaluate.FIGURES)
    cfg = evaluate.EvalConfig("highway", ("St-BP",), trials=2, seed=1, chunk_size=2, figures=True)
    evaluate.run_study(cfg, tmp_path / "run", progress=False)
    assert made == ["highway_study"]  # not the intersection's figures, nor the 4-player episode
