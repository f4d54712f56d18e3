"""Whether the observation model explains a window at the truth (``inference/truth_fit.py``)."""
import dataclasses

import numpy as np
import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import generate_dataset
from bayes_inverse.inference.quality.truth_fit import misfit_at_truth, misfit_threshold
from bayes_inverse.inference.training.train import feature_statistics
from bayes_inverse.inference.vae import StructuredVAE, VAEConfig
from bayes_inverse.solver import SolverOptions


@pytest.fixture(scope="module")
def closed_loop():
    """A closed-loop intersection model (variance 0.1) and a few windows of two episodes."""
    sc = make_scenario("intersection")
    data, _ = generate_dataset(sc, episodes=2, train_episodes=2, seed=3, progress=False)
    rows = np.round(np.linspace(0, len(data) - 1, 6)).astype(np.int64)
    model = StructuredVAE(sc, VAEConfig(latent_dim=2, likelihood_variance=0.1, prediction="closed_loop_braking"),
                          *feature_statistics(data.windows))
    truth = torch.as_tensor(np.asarray(sc.hidden(data.theta[rows])))
    inputs = (torch.as_tensor(data.windows[rows]), torch.as_tensor(data.before[rows]),
              sc.known_parameters(torch.as_tensor(data.theta[rows])))
    return model, truth, inputs


def test_the_closed_loop_explains_its_own_windows_and_a_shifted_feature_is_its_squared_shift(closed_loop):
    model, truth, (w, before, known) = closed_loop
    m = misfit_at_truth(model, truth, w, before, known)
    assert m.shape == (len(w),) and (m < 1e-3).sum() >= len(w) - 1  # the rollout reproduces the data (one may start cold)
    # shifting one feature of every step by d of its standard deviations adds W d^2 / s^2 (the residuals are z-scored)
    d, f = 2.0, 2
    shifted = w.clone()
    shifted[..., f] += d * model.feature_std[f].to(w)
    m2 = misfit_at_truth(model, truth, shifted, before, known)
    fine = m < 1e-3
    expected = model.scenario.window * d**2 / model.config.likelihood_variance
    torch.testing.assert_close(m2[fine], torch.full_like(m2[fine], expected), rtol=0.02, atol=0.05)
    assert expected > misfit_threshold(int(np.prod(w.shape[1:])))  # a misfit: 600 against about 180


def test_a_failed_prediction_is_a_misfit_and_a_window_alone_is_as_in_the_batch(closed_loop):
    model, truth, (w, before, known) = closed_loop
    m = misfit_at_truth(model, truth, w, before, known)
    for i in (0, 3):
        torch.testing.assert_close(misfit_at_truth(model, truth[i : i + 1], w[i : i + 1], before[i : i + 1], known[i : i + 1]),
                                   m[i : i + 1])
    strict = StructuredVAE(model.scenario, dataclasses.replace(model.config, prediction="closed_loop"),
                           model.feature_mean, model.feature_std)  # a rollout whose re-plans failed is no prediction
    failed = misfit_at_truth(strict, truth, w, before, known, solver_options=SolverOptions(max_iter=2, retry=False))
    assert torch.isinf(failed).all()
    with pytest.raises(ValueError, match="one row per window"):
        misfit_at_truth(model, truth[:2], w, before, known)


def test_the_threshold_is_the_chi_square_quantile():
    stats = pytest.importorskip("scipy.stats")
    for k, tol in ((20, 3e-3), (150, 3e-4), (1000, 3e-5)):
        assert misfit_threshold(k) == pytest.approx(stats.chi2.ppf(0.999, k), rel=tol)
    assert misfit_threshold(150, 0.5) == pytest.approx(stats.chi2.ppf(0.5, 150), rel=1e-4)
    for bad in ((0, 0.999), (150, 1.0), (150, 0.0)):
        with pytest.raises(ValueError):
            misfit_threshold(*bad)
