"""The robust observation model (``VAEConfig.outlier_share``): a Gaussian mixed with a broad
component about the same prediction, for windows from another equilibrium than the prediction's."""
import dataclasses
import math

import pytest
import torch
from bayes_inverse.inference.quality.report import reference_key
from bayes_inverse.inference.refinement import log_likelihood
from bayes_inverse.inference.training.forward_kl import _noisy_windows
from bayes_inverse.inference.vae import StructuredVAE


def _robust(model, share=0.05, variance=1.0):
    out = StructuredVAE(model.scenario, dataclasses.replace(model.config, outlier_share=share, outlier_variance=variance),
                        model.feature_mean, model.feature_std)
    out.load_state_dict(model.state_dict())
    return out


def test_without_outliers_the_likelihood_is_the_gaussians(eb_model):
    model = eb_model()
    err = torch.randn(7, 5, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    torch.testing.assert_close(model.negative_log_likelihood(err), (err**2).sum((-1, -2)) / (2 * 0.1), rtol=0, atol=0)


def test_the_robust_likelihood_is_the_mixtures_density_up_to_the_gaussians_constant(eb_model):
    model = _robust(eb_model(), share=0.05, variance=1.0)
    g = torch.Generator().manual_seed(1)
    err = torch.cat([0.3 * torch.randn(4, 5, 3, generator=g, dtype=torch.float64),
                     3.0 * torch.randn(4, 5, 3, generator=g, dtype=torch.float64)])
    narrow = torch.distributions.Normal(0.0, math.sqrt(0.1)).log_prob(err).sum((-1, -2))
    broad = torch.distributions.Normal(0.0, 1.0).log_prob(err).sum((-1, -2))
    log_p = torch.logaddexp(math.log(0.95) + narrow, math.log(0.05) + broad)
    constant = -0.5 * 15 * math.log(2 * math.pi * 0.1)  # the Gaussian's, which the model leaves out
    torch.testing.assert_close(-model.negative_log_likelihood(err), log_p - constant)
    # a window far from the prediction costs the broad component's slope, not the Gaussian's
    far = torch.full((1, 5, 3), 3.0, dtype=torch.float64)
    plain = eb_model().negative_log_likelihood(far)
    assert model.negative_log_likelihood(far) < plain / 5


def test_refinement_log_likelihood_uses_the_models_observation_model(eb_model, highway_data, batch):
    plain = eb_model()
    robust = _robust(plain, share=0.1, variance=2.0)
    rows = list(range(0, len(highway_data), max(1, len(highway_data) // 6)))[:6]
    windows, before, known = batch(highway_data, rows)
    theta = torch.linspace(5.0, 15.0, 4, dtype=torch.float64).view(1, 4, 1).expand(len(rows), 4, 1)
    ll = log_likelihood(plain, theta, windows.double(), before, known)
    llr = log_likelihood(robust, theta, windows.double(), before, known)
    D = highway_data.windows.shape[1] * highway_data.windows.shape[2]
    expected = torch.logaddexp(math.log(0.9) + ll, math.log(0.1) + ll * 0.1 / 2.0 - 0.5 * D * math.log(2.0 / 0.1))
    assert torch.isfinite(ll).all()
    torch.testing.assert_close(llr, expected)


def test_observation_noise_draws_the_mixture(eb_model):
    plain = eb_model()
    g0, g1 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    torch.testing.assert_close(plain.observation_noise((4, 5, 3), g0), math.sqrt(0.1) * torch.randn(4, 5, 3, generator=g1, dtype=torch.float64))
    robust = _robust(plain, share=0.3, variance=4.0)
    noise = robust.observation_noise((20000, 5, 3), torch.Generator().manual_seed(4))
    var = noise.pow(2).mean((-1, -2))
    broad = var > 1.0  # per window: about 0.1 under the narrow component, 4 under the broad one
    assert abs(float(broad.double().mean()) - 0.3) < 0.015
    assert abs(float(var[broad].mean()) - 4.0) < 0.1 and abs(float(var[~broad].mean()) - 0.1) < 0.005
    # the sleep encoder's simulated windows carry the model's noise
    mean = torch.zeros(8, 5, plain.feature_mean.numel(), dtype=torch.float64)
    a = _noisy_windows(robust, mean, torch.Generator().manual_seed(5))
    b = robust.observation_noise(mean.shape, torch.Generator().manual_seed(5)) * robust.feature_std + robust.feature_mean
    torch.testing.assert_close(a, b.to(a))


def test_bad_outlier_settings_are_refused(eb_model):
    model = eb_model()
    with pytest.raises(ValueError, match="outlier_share"):
        _robust(model, share=1.0)
    with pytest.raises(ValueError, match="outlier_variance"):
        _robust(model, share=0.05, variance=0.05)


def test_the_reference_cache_key_holds_the_outlier_component(eb_model, tmp_path):
    path = tmp_path / "d.npz"
    path.write_bytes(b"data")
    plain, robust = eb_model(), _robust(eb_model(), share=0.05)
    a, b = (reference_key(m, str(path), 0, 10, 5, 20) for m in (plain, robust))
    assert "outlier_share" not in a and b["outlier_share"] == 0.05 and b["outlier_variance"] == 1.0
