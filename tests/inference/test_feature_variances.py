"""The VAE's per-feature observation variance (``VAEConfig.feature_variances``), for data whose
observation noise differs between features in z-scored units, and the variances that match a
noise level (``noise_feature_variances``)."""
import dataclasses
import math

import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.inference.checkpoints import load_model, save_model
from bayes_inverse.inference.quality.truth_fit import misfit_at_truth
from bayes_inverse.inference.training.train import TrainConfig
from bayes_inverse.inference.vae import StructuredVAE, VAEConfig, default_config
from bayes_inverse.inference.vae_config import noise_feature_variances

SC = make_scenario("intersection")
STD = torch.tensor([0.36, 0.12, 0.33, 0.40])


def _model(**kw):
    return StructuredVAE(SC, dataclasses.replace(default_config(SC), **kw), torch.zeros(4), STD)


def test_equal_variances_are_the_scalar_model_and_unequal_ones_weigh_each_feature():
    err = torch.randn(6, SC.window, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    scalar = _model(likelihood_variance=0.3)
    same = _model(feature_variances=(0.3,) * 4)
    torch.testing.assert_close(same.negative_log_likelihood(err), scalar.negative_log_likelihood(err))
    v = (0.5, 0.01, 0.02, 0.2)
    model = _model(feature_variances=v)
    want = sum((err[..., f] ** 2).sum(-1) / (2 * v[f]) for f in range(4))
    torch.testing.assert_close(model.negative_log_likelihood(err), want)
    # up to its constant, the Gaussian density of diag(v) per step
    dens = torch.distributions.Normal(0.0, torch.tensor(v, dtype=torch.float64).sqrt()).log_prob(err).sum((-1, -2))
    const = -0.5 * SC.window * sum(math.log(2 * math.pi * x) for x in v)
    torch.testing.assert_close(-model.negative_log_likelihood(err), dens - const)


def test_the_misfit_at_the_truth_is_in_units_of_each_features_variance():
    import numpy as np

    rng = np.random.default_rng(2)
    x0 = torch.as_tensor(SC.sample_initial_states(rng, 3))
    theta = torch.as_tensor(SC.sample_parameters(rng, 3)[0])
    scalar, per = _model(likelihood_variance=0.5), _model(feature_variances=(0.5, 0.5, 0.5, 0.125))
    windows = torch.randn(3, SC.window, 4, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    args = (SC.hidden(theta), windows, x0, SC.known_parameters(theta))
    m_scalar, m_per = misfit_at_truth(scalar, *args), misfit_at_truth(per, *args)
    assert (m_per > m_scalar).all()  # the heading's errors count 4x


def test_the_models_noise_has_the_variances():
    v = (0.5, 0.01, 0.04, 0.2)
    draws = _model(feature_variances=v).observation_noise((4000, SC.window, 4), torch.Generator().manual_seed(1))
    torch.testing.assert_close(draws.var(dim=(0, 1)), torch.tensor(v, dtype=torch.float64), rtol=0.03, atol=0)


def test_the_variances_survive_saving_and_training_configs(tmp_path):
    model = _model(feature_variances=(0.5, 0.01, 0.04, 0.2))
    back = load_model(save_model(model, tmp_path / "m.pt"), SC)
    assert back.config.feature_variances == (0.5, 0.01, 0.04, 0.2)
    cfg = TrainConfig("data.npz", vae={"feature_variances": [0.5, 0.01, 0.04, 0.2]})
    assert cfg.model_config(SC).feature_variances == (0.5, 0.01, 0.04, 0.2)


@pytest.mark.parametrize(("kw", "match"), [
    ({"feature_variances": (0.1, 0.1)}, "4 finite numbers"),
    ({"feature_variances": (0.1, 0.0, 0.1, 0.1)}, "4 finite numbers"),
    ({"feature_variances": (0.1,) * 4, "outlier_share": 0.05}, "outlier_share"),
])
def test_bad_variances_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        _model(**kw)


def test_variances_matching_a_noise_level():
    v = noise_feature_variances([0.0, 0.03, 0.03, 0.03], [0.36, 0.12, 0.33, 0.40])
    assert v[1] == pytest.approx(0.0625) and v[2] == pytest.approx((0.03 / 0.33) ** 2)
    assert v[0] == pytest.approx(min(v[1:]))  # the robot's exact feature: the least noisy one's
    with pytest.raises(ValueError, match="some noisy feature"):
        noise_feature_variances([0.0] * 4, [1.0] * 4)
    assert VAEConfig().feature_variances == ()


def test_empirical_bayes_refuses_feature_variances():
    from bayes_inverse.inference.empirical_bayes.empirical_prior import fit_empirical_prior

    model = _model(feature_variances=(0.1,) * 4, decoder="identity", latent_dim=SC.hidden_dim, latent_prior="mixture")
    with pytest.raises(ValueError, match="scalar likelihood_variance"):
        fit_empirical_prior(model, None)
