"""Two study runs paired per trial: the losses to GT counted by hand, the exact McNemar test."""
import json

import pytest
from bayes_inverse.evaluation import compare_runs


def write_run(root, agent_distances, gt_distances, modes):
    for agent, dist in {"GT": gt_distances, **agent_distances}.items():
        (root / agent).mkdir(parents=True)
        lines = [json.dumps({"trial": t, "min_distance": d, "robot_cost": 1.0 + 0.1 * (agent != "GT"), "mode": m})
                 for t, (d, m) in enumerate(zip(dist, modes))]
        (root / agent / "chunk_0.jsonl").write_text("\n".join(lines) + "\n")
    return root


def test_losses_are_paired_per_trial(tmp_path, capsys):
    gt, modes = [0.30] * 6, [0, 0, 0, 1, 1, 1]
    a = write_run(tmp_path / "a", {"X": [0.25, 0.25, 0.30, 0.25, 0.30, 0.30]}, gt, modes)  # losses: trials 0, 1, 3
    b = write_run(tmp_path / "b", {"X": [0.25, 0.30, 0.30, 0.30, 0.25, 0.295]}, gt, modes)  # 0, 4 (5: within 0.01)
    row = compare_runs.compare(a, b, ["X"])["agents"]["X"]
    assert row["trials"] == 6
    assert (row["losses_only_a"], row["losses_only_b"], row["losses_both"]) == (2, 1, 1)
    assert row["loss_percent"] == pytest.approx([50.0, 100 / 3])
    assert row["loss_percent_by_true_mode"] == {0: pytest.approx([200 / 3, 100 / 3]), 1: pytest.approx([100 / 3, 100 / 3])}
    assert row["cost_minus_gt_mean"] == pytest.approx([0.1, 0.1])
    assert row["max_abs_delta_d"] == pytest.approx([0.05, 0.05])
    assert row["mcnemar_p"] == pytest.approx(1.0)  # 2 against 1 discordant trials
    compare_runs.main([str(a), str(b), "--agents", "X", "--json", str(tmp_path / "out.json")])
    assert json.loads((tmp_path / "out.json").read_text())["agents"]["X"]["losses_both"] == 1
    assert '"losses_only_a": 2' in capsys.readouterr().out


def test_exact_mcnemar():
    assert compare_runs.mcnemar_p(0, 0) == 1.0
    assert compare_runs.mcnemar_p(5, 0) == pytest.approx(2 / 32)  # two-sided: 2 * (1/2)^5
    assert compare_runs.mcnemar_p(3, 7) == compare_runs.mcnemar_p(7, 3) == pytest.approx(2 * 176 / 1024)
    from scipy.stats import binomtest

    for a, b in ((76, 43), (1, 9), (12, 12), (30, 0)):  # the intersection study's St-BP first
        assert compare_runs.mcnemar_p(a, b) == pytest.approx(binomtest(a, a + b, 0.5).pvalue, rel=1e-9, abs=1e-15)


def test_runs_of_other_trials_are_refused(tmp_path):
    a = write_run(tmp_path / "a", {"X": [0.3, 0.3, 0.3]}, [0.3] * 3, [0, 0, 0])
    b = write_run(tmp_path / "b", {"X": [0.3, 0.3]}, [0.3] * 2, [0, 0])
    with pytest.raises(ValueError, match="different trials"):
        compare_runs.compare(a, b, ["X"])
    with pytest.raises(ValueError, match="no folder of agent 'Y'"):
        compare_runs.compare(a, a, ["Y"])
