"""The St-BP report recomputes the samples St-BP planned with and splits its safety by their mode."""
import numpy as np
import pytest
from bayes_inverse.envs.scenarios import make_scenario
from bayes_inverse.evaluation import analysis, stbp_report
from bayes_inverse.evaluation.harness import load_arrays, load_records


@pytest.fixture()
def run(st_bp_run):
    return st_bp_run


def test_recomputed_samples_are_the_recorded_ones_and_the_split_adds_up(run, capsys):
    rep = stbp_report.prior_sample_split(run, thresholds=[0.5])
    arrays = load_arrays(run / "St-BP")
    sc = make_scenario("intersection")
    est, true, _, _ = analysis.estimate_modes(sc, arrays)  # from the samples St-BP recorded while it ran
    wrong = est[:, -1] != true
    allrow = rep["settings"]["all"]
    assert allrow["trials"] == 4 and allrow["wrong_mode"]["count"] == int(wrong.sum())
    assert allrow["wrong_trials"] + allrow["right_trials"] == 4
    assert sum(r["trials"] for g, r in rep["settings"].items() if g != "all") == 4
    # the report's numbers, recomputed here from the records
    gt = load_records(run / "GT")
    st = {r["trial"]: r for r in load_records(run / "St-BP")}
    clean = [r["min_distance"] for r in gt if r["robot_fallback_steps"] == 0 and r["human_fallback_steps"] == 0]
    assert rep["threshold"] == min(clean)
    d = np.array([st[t]["min_distance"] for t in sorted(st)])
    dd = d - np.array([r["min_distance"] for r in sorted(gt, key=lambda r: r["trial"])])
    for c in (0.5, rep["threshold"]):
        assert allrow["collision"][f"{c:.4f}"]["all"]["count"] == int((d < c).sum())
    for name, k in (("wrong", wrong), ("right", ~wrong)):
        assert allrow[f"{name}_trials"] == int(k.sum())
        assert allrow[f"delta_d_median_{name}"] == (pytest.approx(float(np.median(dd[k]))) if k.any() else None)
    stbp_report.main([str(run), "--thresholds", "0.12"])
    out = capsys.readouterr().out
    assert "| all | 4 |" in out and "collides at 0.1200" in out
    again = stbp_report.prior_sample_split(run, thresholds=[rep["threshold"], 0.5, 0.5])
    assert again["thresholds"] == [rep["threshold"], 0.5]  # each threshold one column


def test_a_folder_without_st_bp_is_a_clear_error(tmp_path):
    (tmp_path / "config.json").write_text('{"scenario": "intersection", "trials": 1, "seed": 0, "chunk_size": 1}')
    with pytest.raises(ValueError, match="no GT records"):
        stbp_report.prior_sample_split(tmp_path)
