"""The closest-approach report pairs every trial with GT's and reads the estimate there."""
import json

import numpy as np
import pytest
from bayes_inverse.envs.scenarios import make_scenario
from bayes_inverse.evaluation import analysis, approach_report
from bayes_inverse.evaluation.harness import load_arrays, load_records


@pytest.fixture()
def run(st_bp_run):
    return st_bp_run


def test_closest_approach_and_slowing_on_a_made_up_trajectory():
    sc = make_scenario("intersection")
    T = 10
    x = np.zeros((1, T + 1, 8))
    x[0, :, 1] = np.linspace(-1, 0, T + 1)  # the robot drives north along x = 0
    x[0, :, 4] = 0.3
    x[0, :, 5] = np.linspace(1, -1, T + 1)  # the human south along x = 0.3: nearest where the y's meet
    step, dist, who = approach_report.closest_approach(sc, x)
    d = np.hypot(x[0, :, 0] - x[0, :, 4], x[0, :, 1] - x[0, :, 5])
    assert step[0] == d.argmin() and dist[0] == pytest.approx(d.min()) and who[0] == 1
    v = np.array([0.0, 0.1, 0.2, 0.2, 0.15, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2])
    x[0, :, 2] = v
    assert approach_report._yields(x, np.array([6]), 2, 0.2)[0]  # slowed to 0.15 after reaching the limit
    assert not approach_report._yields(x, np.array([3]), 2, 0.2)[0]  # not before the closest approach
    x[0, :, 2] = np.minimum(v, 0.1)
    assert not approach_report._yields(x, np.array([9]), 2, 0.2)[0]  # never at the limit: not "slowing"


def test_the_report_pairs_trials_and_matches_the_records(run, capsys, tmp_path):
    rep = approach_report.approach(run)
    rows = rep["agents"]["St-BP"]
    assert rep["speed_limit"] == pytest.approx(0.2)
    assert sum(r["trials"] for k, r in rows.items() if k.startswith("all/")) == 4
    assert sum(r["trials"] for k, r in rows.items() if not k.startswith("all/")) == 4
    # the distances at the closest approach are the study's recorded minimum distances
    sc = make_scenario("intersection")
    for agent in ("GT", "St-BP"):
        a = load_arrays(run / agent)
        order = np.argsort(a["trials"])
        _, dist, _ = approach_report.closest_approach(sc, a["states"][order])
        recs = load_records(run / agent)
        np.testing.assert_allclose(dist, [r["min_distance"] for r in recs], rtol=0, atol=1e-9)
    gt = {r["trial"]: r["min_distance"] for r in load_records(run / "GT")}
    dd = np.array([r["min_distance"] - gt[r["trial"]] for r in load_records(run / "St-BP")])
    loses = sum(r["trials"] for k, r in rows.items() if k.startswith("all/loses"))
    assert loses == int((dd < -0.01).sum())
    # St-BP's one sample is its estimate at every step: its mode there is the sample's mode
    a = load_arrays(run / "St-BP")
    est, true, _, _ = analysis.estimate_modes(sc, a)
    wrong = sum(r["estimate"]["wrong_mode"]["count"] for k, r in rows.items() if k.startswith("all/"))
    assert wrong == int((est[:, 0] != true).sum())
    assert all(r["estimate"]["source"] == "prior sample" for r in rows.values())
    approach_report.main([str(run), "--json", str(tmp_path / "approach.json")])
    out = capsys.readouterr().out
    assert "| St-BP | all |" in out and json.loads((tmp_path / "approach.json").read_text())["agents"]["St-BP"]


def test_missing_gt_or_agent_is_a_clear_error(tmp_path, run):
    (tmp_path / "config.json").write_text('{"scenario": "intersection", "agents": ["St-BP"], "trials": 1, "seed": 0, "chunk_size": 1}')
    with pytest.raises(ValueError, match="no GT records"):
        approach_report.approach(tmp_path)
    with pytest.raises(ValueError, match="no records of agent 'B-MAP'"):
        approach_report.approach(run, ["B-MAP"])
