"""The MLE's feature weights: the weighted misfit, its residual and Jacobian, the weights from
observation noise, and that weighting by the noise helps where the features' noise differs."""
import numpy as np
import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.inference.mle import MLEConfig, MLEstimator, noise_feature_weights


def test_weights_from_noise():
    assert noise_feature_weights([0.1, 0.1]) == (1.0, 1.0)
    assert noise_feature_weights([0.0, 0.0]) == (1.0, 1.0)
    np.testing.assert_allclose(noise_feature_weights([0.0, 0.02, 0.02, 0.05]), [1.0, 1.0, 1.0, 0.16])
    with pytest.raises(ValueError, match="standard deviations"):
        noise_feature_weights([0.1, -1.0])


def test_the_weighted_misfit_is_the_weighted_sum_of_the_features_misfits(prediction_windows):
    sc = make_scenario("intersection")
    windows, x0, theta = prediction_windows(sc, 4, seed=1)
    est = MLEstimator(sc).uniform_guess(4, torch.Generator().manual_seed(0))
    per = []
    for k in range(4):
        w = [1e-12] * 4
        w[k] = 1.0
        per.append(MLEstimator(sc, MLEConfig(feature_weights=tuple(w))).loss(est, windows, x0, theta)[0])
    weights = (0.5, 2.0, 3.0, 0.25)
    loss, _ = MLEstimator(sc, MLEConfig(feature_weights=weights)).loss(est, windows, x0, theta)
    expected = sum(w * p for w, p in zip(weights, per))
    torch.testing.assert_close(loss, expected, rtol=1e-9, atol=1e-12)
    plain, _ = MLEstimator(sc).loss(est, windows, x0, theta)
    torch.testing.assert_close(plain, sum(per), rtol=1e-9, atol=1e-9)
    # the Gauss-Newton residual and Jacobian carry the square roots of the weights
    r, J, _ = MLEstimator(sc).residual_jacobian(est, windows, x0, theta)
    rw, Jw, _ = MLEstimator(sc, MLEConfig(feature_weights=weights)).residual_jacobian(est, windows, x0, theta)
    scale = torch.tensor(weights, dtype=torch.float64).sqrt().repeat(sc.window)
    torch.testing.assert_close(rw, r * scale)
    torch.testing.assert_close(Jw, J * scale[:, None])
    torch.testing.assert_close((rw**2).sum(-1), loss, rtol=1e-9, atol=1e-12)


def test_weighting_by_the_noise_helps_where_one_feature_is_much_noisier(prediction_windows):
    sc = make_scenario("intersection")
    windows, x0, theta = prediction_windows(sc, 16, seed=4)
    std = torch.tensor([0.0, 0.004, 0.004, 0.3], dtype=torch.float64)  # robot.py, human px, py, heading
    noisy = windows + std * torch.randn(windows.shape, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    truth = sc.hidden(theta)
    guess = MLEstimator(sc).uniform_guess(16, torch.Generator().manual_seed(6))
    errors = {}
    for name, cfg in (("plain", MLEConfig()), ("weighted", MLEConfig(feature_weights=noise_feature_weights(std)))):
        est, _, _ = MLEstimator(sc, cfg).update(guess, noisy, x0, theta, steps=6)
        errors[name] = (est - truth).norm(dim=-1)
    assert errors["weighted"].median() < 0.8 * errors["plain"].median(), errors


@pytest.mark.parametrize("bad", [(1.0, -1.0, 1.0, 1.0), (1.0, float("nan"), 1.0, 1.0), (True, 1.0, 1.0, 1.0)])
def test_bad_weights_are_refused(bad):
    with pytest.raises(ValueError, match="feature_weights"):
        MLEConfig(feature_weights=bad)


def test_weights_must_match_the_features():
    with pytest.raises(ValueError, match="one weight per observed feature"):
        MLEstimator(make_scenario("intersection"), MLEConfig(feature_weights=(1.0, 1.0)))
