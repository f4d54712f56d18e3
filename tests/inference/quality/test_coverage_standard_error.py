"""``posterior_metrics.coverage_standard_error``: coverage's error with an episode's windows as one cluster."""
import numpy as np
import torch
from bayes_inverse.inference.quality.posterior_metrics import coverage, coverage_standard_error


def test_one_window_per_episode_is_the_binomial_error():
    ranks = torch.as_tensor(np.random.default_rng(0).uniform(size=200))
    mask = np.ones(200, dtype=bool)
    p = coverage(ranks, mask, levels=(0.5,))["0.50"] / 100
    se = coverage_standard_error(ranks, mask, np.arange(200), 0.5)
    np.testing.assert_allclose(se, 100 * np.sqrt(p * (1 - p) / 200 * 200 / 199), rtol=1e-12)


def test_repeated_windows_of_an_episode_add_no_information():
    """Each episode's window repeated 10 times: the same coverage and the same error, where the
    binomial error of 10x the windows would be sqrt(10) times smaller."""
    ranks = torch.as_tensor(np.random.default_rng(1).uniform(size=40))
    once = coverage_standard_error(ranks, np.ones(40, dtype=bool), np.arange(40), 0.9)
    tenfold = coverage_standard_error(ranks.repeat_interleave(10), np.ones(400, dtype=bool), np.repeat(np.arange(40), 10), 0.9)
    np.testing.assert_allclose(tenfold, once, rtol=1e-12)
    mask = np.zeros(400, dtype=bool)
    mask[:10] = True  # one episode: no spread to estimate
    assert np.isnan(coverage_standard_error(ranks.repeat_interleave(10), mask, np.repeat(np.arange(40), 10), 0.9))
