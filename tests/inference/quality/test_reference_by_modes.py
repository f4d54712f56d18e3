"""The report's reference posterior by modes (``reference_posterior.importance_posterior`` with
``mode_probs``): the true prior's draws within modes allocated by a guess of the posterior's
mode masses, weighed back to the same target."""
import numpy as np
import pytest
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import generate_dataset
from bayes_inverse.inference.checkpoints import SHIPPED, load_model
from bayes_inverse.inference.quality.posterior_metrics import mode_mass
from bayes_inverse.inference.quality.reference_posterior import importance_posterior, reference_key


@pytest.fixture(scope="module")
def intersection_windows():
    sc = make_scenario("intersection")
    data, _ = generate_dataset(sc, episodes=2, train_episodes=1, seed=4, progress=False)
    return data, np.array([2, 20, 40])


@pytest.fixture(scope="module")
def highway_windows():
    sc = make_scenario("highway")
    data, _ = generate_dataset(sc, episodes=2, train_episodes=1, seed=4, progress=False)
    return data, np.array([0, 15, 30])


def test_every_scenarios_modes_are_drawn_with_their_weights_and_are_separate():
    """``mode_weights`` is what ``sample_parameters`` draws modes with; a draw of a mode has
    nearly all its summary density in that mode's component (what makes a reference by modes
    weigh it by ``w_m / a_m``), and ``mode_of`` is the weighted densities' argmax."""
    for name in ("highway", "intersection", "intersection4", "merge"):
        sc = make_scenario(name)
        rng = np.random.default_rng(0)
        _, modes = sc.sample_parameters(rng, 40000)
        share = np.bincount(modes, minlength=len(sc.mode_names)) / len(modes)
        assert np.abs(share - sc.mode_weights).max() < 0.015, (name, share)
        for m in range(len(sc.mode_names)):
            theta, _ = sc.sample_parameters(rng, 2000, modes=np.full(2000, m))
            dens = sc.mode_log_densities(theta)
            own = np.exp(dens[:, m] - np.logaddexp.reduce(dens, -1))
            assert np.median(own) > 1 - 1e-9 and (own < 0.5).mean() < 1e-3, (name, m)
            np.testing.assert_array_equal(sc.mode_of(theta), (dens + sc._mode_components()[2]).argmax(1))


def test_a_reference_by_modes_has_the_plain_references_target(highway_windows):
    """Allocated mostly to the wrong mode or mostly to the right one, the reference by modes gives
    the plain reference's posterior mean and mode masses (within Monte Carlo error), and the
    better allocation has the larger effective sample size (highway: slow and fast drivers)."""
    data, idx = highway_windows
    model = load_model(SHIPPED / "highway.pt")
    sc = model.scenario
    n = 1000
    plain_s, plain_w = importance_posterior(model, data, idx, n, np.random.default_rng(0))
    plain_mean = (plain_w[..., None] * plain_s).sum(1)
    plain_var = (plain_w[..., None] * (plain_s - plain_mean[:, None]) ** 2).sum(1)
    plain_ess = 1 / (plain_w**2).sum(-1)
    true_mode = sc.mode_of(data.theta[idx])
    right = np.eye(2)[true_mode] * 0.9 + 0.05
    wrong = 1 - right
    results = {}
    for name, probs in (("right", right), ("wrong", wrong)):
        s, w = importance_posterior(model, data, idx, n, np.random.default_rng(1), mode_probs=probs)
        ess = 1 / (w**2).sum(-1)
        results[name] = (s, w, ess)
        # within 4 standard errors of the difference of two self-normalized estimates
        se = (plain_var * (1 / plain_ess + 1 / ess)[:, None]).sqrt()
        assert ((w[..., None] * s).sum(1) - plain_mean).abs().le(4 * se + 1e-9).all(), (name, ess, plain_ess)
        np.testing.assert_allclose(mode_mass(sc, s, data.theta[idx], w), mode_mass(sc, plain_s, data.theta[idx], plain_w), atol=0.05)
    assert (results["right"][2] > results["wrong"][2]).all()


def test_a_reference_by_modes_refuses_bad_allocations(intersection_windows):
    data, idx = intersection_windows
    model = load_model(SHIPPED / "intersection.pt")
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="mode_probs must be finite"):
        importance_posterior(model, data, idx, 8, rng, mode_probs=np.ones((2, 2)))
    with pytest.raises(ValueError, match="positive sum"):
        importance_posterior(model, data, idx, 8, rng, mode_probs=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="defensive"):
        importance_posterior(model, data, idx, 8, rng, mode_probs=np.ones((3, 2)), defensive=0.0)


def test_the_reference_key_of_a_reference_by_modes_holds_its_allocation(tmp_path, intersection_windows):
    data, _ = intersection_windows
    path = str(data.save(tmp_path / "i.npz"))
    model = load_model(SHIPPED / "intersection.pt")
    plain = reference_key(model, path, 0, 10, 2, 8)
    a = reference_key(model, path, 0, 10, 2, 8, np.array([[0.5, 0.5], [0.9, 0.1]]))
    b = reference_key(model, path, 0, 10, 2, 8, np.array([[0.5, 0.5], [0.8, 0.2]]))
    assert "proposal" not in plain and a["proposal"] == "modes" and a != b


def test_the_report_with_a_reference_by_modes(tmp_path, intersection_windows):
    """``build_report(reference_proposal="modes", learned_prior_exact=False)``: the record names
    the proposal, leaves the learned prior's exact posterior out, and the markdown renders."""
    from bayes_inverse.inference.quality.report import build_report, markdown

    data, _ = intersection_windows
    path = str(data.save(tmp_path / "i.npz"))
    rep = build_report(str(SHIPPED / "intersection.pt"), path, windows=6, samples=50, mle_calls=0, is_windows=2, is_samples=16,
                       reference_proposal="modes", learned_prior_exact=False)
    isr = rep["importance_sampling"]
    assert isr["proposal"] == "modes" and isr["windows"] == 2
    assert "exact under the learned prior" not in isr["posteriors"]
    assert isr["posteriors"]["VAE"]["energy_distance_to_learned_prior_exact"] is None
    assert "Reference posterior" in markdown(rep)
    with pytest.raises(ValueError, match="reference_proposal must be one of"):
        build_report(str(SHIPPED / "intersection.pt"), path, windows=6, reference_proposal="encoder")


def test_under_a_flat_likelihood_a_reference_by_modes_is_the_prior(highway_windows):
    """With an uninformative observation model the posterior is the prior: whatever the
    allocation, the reference's mass per mode is the prior's mode weights, not the allocation
    (5000 draws: the bound is over 3 standard errors of the mass for the most uneven one)."""
    import dataclasses

    data, idx = highway_windows
    model = load_model(SHIPPED / "highway.pt")
    model.config = dataclasses.replace(model.config, likelihood_variance=1e12)
    sc = model.scenario
    probs = np.array([[0.95, 0.05], [0.05, 0.95], [0.7, 0.3]])
    s, w = importance_posterior(model, data, idx, 5000, np.random.default_rng(2), mode_probs=probs)
    np.testing.assert_allclose(mode_mass(sc, s, data.theta[idx], w), np.tile(sc.mode_weights, (3, 1)), atol=0.06)
