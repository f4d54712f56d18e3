import numpy as np
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import generate_dataset
from bayes_inverse.inference.checkpoints import SHIPPED
from bayes_inverse.inference.report import build_report, energy_distance, kde_nll, markdown


def test_kde_nll_and_energy_distance():
    g = torch.Generator().manual_seed(0)
    s = torch.randn(2, 4000, 1, generator=g, dtype=torch.float64)
    nll = kde_nll(s, torch.zeros(2, 1, dtype=torch.float64))
    assert abs(nll.mean().item() - 0.5 * np.log(2 * np.pi)) < 0.05  # -log N(0; 0, 1)
    w = torch.full((2, 4000), 1 / 4000, dtype=torch.float64)
    assert energy_distance(s, w, s + 0.0).max() < 1e-6
    assert energy_distance(s, w, s + 1.0).min() > 0.5


def test_report_on_a_few_held_out_windows(tmp_path):
    sc = make_scenario("highway")
    data, _ = generate_dataset(sc, episodes=4, train_episodes=2, seed=5, progress=False)
    path = data.save(tmp_path / "h.npz")
    rep = build_report(str(SHIPPED / "highway.pt"), str(path), windows=12, samples=200, mle_calls=1, is_windows=2, is_samples=64)
    row = rep["table"]["all"]
    assert row["windows"] == 12 and all(row[k] is not None for k in ("VAE posterior mean", "VAE MAP", "R-MLE", "BP-MLE"))
    assert "blocked (v_ref < v_des)" in rep["table"] or "free (v_ref >= v_des)" in rep["table"]
    assert rep["importance_sampling"]["windows"] == 2
    assert "| all | 12 |" in markdown(rep)
