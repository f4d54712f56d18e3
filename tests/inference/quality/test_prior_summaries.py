"""Prior summaries (``inference/prior_summaries.py``): per mode and, for the 4-player scenario,
per human."""
import numpy as np
import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.inference.quality.prior_summaries import humans_of, largest_errors, per_human_summary, prior_summary


class _TruePrior:
    """A stand-in belief whose prior samples are the scenario's true prior's (another seed),
    optionally with human 0's left share set to ``left0``."""

    def __init__(self, scenario, left0=None):
        self.scenario, self.left0 = scenario, left0

    def prior_samples(self, n, generator):
        rng = np.random.default_rng(int(torch.randint(2**31, (1,), generator=generator)) + 1)
        modes = rng.integers(0, 8, n)
        if self.left0 is not None:
            modes = (modes & ~1) | (rng.random(n) >= self.left0)
        theta, _ = self.scenario.sample_parameters(rng, n, modes)
        return torch.as_tensor(np.asarray(self.scenario.hidden(theta)))


@pytest.fixture(scope="module")
def four():
    return make_scenario("intersection4")


def test_true_prior_samples_match_per_human(four):
    """Samples of the true prior: every human's left and straight weight near 0.5 and its means
    near the true ones; the joint summary's weights add to 1 over the 8 modes."""
    assert humans_of(four) == 3 and humans_of(make_scenario("intersection")) == 1
    rows = per_human_summary(_TruePrior(four), four, n=20000, seed=0)
    assert [r["human"] for r in rows] == [0, 1, 2] and all(set(r) == {"human", "left", "straight"} for r in rows)
    big = largest_errors(rows)
    assert big["weight_error"] < 0.02 and big["mean_error"] < 0.01, big
    joint = prior_summary(_TruePrior(four), four, n=20000, seed=0)
    assert len(joint) == 8 and abs(sum(r["weight"] for r in joint.values()) - 1) < 1e-9


def test_a_human_s_wrong_share_shows_in_its_row_only(four):
    """Human 0 turning left in 30 % of the samples: its row says 0.3, the others' 0.5."""
    rows = per_human_summary(_TruePrior(four, left0=0.3), four, n=20000, seed=0)
    assert abs(rows[0]["left"]["weight"] - 0.3) < 0.02 and abs(rows[0]["left"]["true_weight"] - 0.5) < 0.02
    assert all(abs(r["left"]["weight"] - 0.5) < 0.02 for r in rows[1:])
    assert abs(largest_errors(rows)["weight_error"] - 0.2) < 0.03


def test_the_report_shows_each_humans_prior(four):
    """A report with a per-human summary lists every human's modes in its markdown."""
    from bayes_inverse.inference.quality.report import markdown

    rows = per_human_summary(_TruePrior(four, left0=0.3), four, n=2000, seed=0)
    text = markdown({"model": "m.pt", "dataset": "d.npz", "scenario": "intersection4", "windows": 0, "samples": 0,
                     "mle_gradient_steps": 0, "table": {}, "calibration": {"levels": [], "coverage": {}},
                     "prior_per_human": rows})
    lines = [line for line in text.splitlines() if line.startswith("| 0 | left") or line.startswith("| 2 | straight")]
    assert len(lines) == 2 and f"{rows[0]['left']['weight']:.3f}" in lines[0]
