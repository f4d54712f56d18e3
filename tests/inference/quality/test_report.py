import dataclasses
import math

import numpy as np
import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import generate_dataset
from bayes_inverse.envs.observation import ObservationLayout
from bayes_inverse.inference.checkpoints import SHIPPED
from bayes_inverse.inference.quality.posterior_metrics import coverage, energy_distance, hdr_rank, kde_nll, mode_mass
from bayes_inverse.inference.quality.report import (
    MISFIT,
    OUTSIDE,
    SATURATED,
    build_report,
    decoder_saturation,
    markdown,
    reliability_figure,
)
from bayes_inverse.inference.quality.window_support import features_outside_training_range, outside_training_range


def test_kde_nll_and_energy_distance():
    g = torch.Generator().manual_seed(0)
    s = torch.randn(2, 4000, 1, generator=g, dtype=torch.float64)
    nll = kde_nll(s, torch.zeros(2, 1, dtype=torch.float64))
    assert abs(nll.mean().item() - 0.5 * np.log(2 * np.pi)) < 0.05  # -log N(0; 0, 1)
    w = torch.full((2, 4000), 1 / 4000, dtype=torch.float64)
    assert energy_distance(s, w, s + 0.0).max() < 1e-6
    assert energy_distance(s, w, s + 1.0).min() > 0.5


def test_unbiased_energy_distance_removes_the_finite_sample_bias():
    # 4000 pairs of 20-sample sets: N(0, 1) against N(1, 1), whose squared energy distance is
    # 2 E|X - Y| - E|X - X'| - E|Y - Y'| with X - Y ~ N(-1, 2) and X - X' ~ N(0, 2)
    g = torch.Generator().manual_seed(3)
    x = torch.randn(4000, 20, 1, generator=g, dtype=torch.float64)
    y = 1.0 + torch.randn(4000, 20, 1, generator=g, dtype=torch.float64)
    w = torch.full((4000, 20), 1 / 20, dtype=torch.float64)
    e_xy = math.sqrt(2) * math.sqrt(2 / math.pi) * math.exp(-0.25) + (1 - 2 * 0.5 * math.erfc(1 / 2))
    truth = 2 * e_xy - 2 * (2 / math.sqrt(math.pi))
    plain = energy_distance(x, w, y) ** 2
    fixed = energy_distance(x, w, y, unbiased=True) ** 2
    se = float(fixed.std()) / math.sqrt(4000)
    assert abs(float(fixed.mean()) - truth) < 4 * se  # unbiased
    assert float(plain.mean()) - truth > 0.08  # the V-statistic: + 2 (1/20) E|X - X'| = +0.113
    # weighted samples: the correction uses the weights' effective size
    wx = torch.softmax(torch.randn(4000, 20, generator=g, dtype=torch.float64), -1)
    fixed_w = energy_distance(x, wx, y, unbiased=True) ** 2
    assert abs(float(fixed_w.mean()) - truth) < 4 * float(fixed_w.std()) / math.sqrt(4000)


def test_hdr_rank_is_uniform_for_a_calibrated_posterior_and_not_for_an_overconfident_one():
    g = torch.Generator().manual_seed(1)
    B, S = 400, 400
    truth = torch.randn(B, 2, generator=g, dtype=torch.float64)  # truths drawn from the posterior N(0, I) itself
    post = torch.randn(B, S, 2, generator=g, dtype=torch.float64)
    cov = coverage(hdr_rank(post, truth), np.ones(B, dtype=bool))
    assert abs(cov["0.50"] - 50) < 7 and abs(cov["0.90"] - 90) < 5
    narrow = coverage(hdr_rank(0.3 * post, truth), np.ones(B, dtype=bool))  # too sharp: covers the truth too rarely
    assert narrow["0.90"] < 50
    assert coverage(torch.zeros(3), np.zeros(3, dtype=bool)) is None


def _check_table_against_its_building_blocks(rep, sc, data):
    """The report's columns recomputed from its inputs with its building blocks, drawn in the
    report's order from its seed (0): the posterior samples, k-means, the two MLE starts; each
    group's row is the mean over that group's windows. Then the posterior-mean error against an
    independent value: the encoder's Gaussian (a 1-D latent) integrated by Gauss-Hermite
    quadrature, which the 200 samples' mean must meet within 4 standard errors."""
    from bayes_inverse.inference import load_model
    from bayes_inverse.inference.belief import Belief, kmeans
    from bayes_inverse.inference.mle import MLEstimator
    from bayes_inverse.inference.quality.reference_posterior import report_windows

    model = load_model(SHIPPED / "highway.pt")
    _, sub = report_windows(data, 12, 0)
    g = torch.Generator().manual_seed(0)
    w = torch.as_tensor(sub.windows, dtype=torch.float32)
    truth = torch.as_tensor(sc.hidden(sub.theta))
    before, known = torch.as_tensor(sub.before), sc.known_parameters(torch.as_tensor(sub.theta))
    belief = Belief(model, 200)
    post = belief.posterior_samples(w, generator=g, before=before, theta_known=known).double()
    mean_err = (post.mean(1) - truth).norm(dim=-1)
    map_err = (kmeans(post, 2, generator=g).heaviest() - truth).norm(dim=-1)
    mle = MLEstimator(sc)
    mle_err = {}
    for name, est in (("R-MLE", mle.uniform_guess(12, g)), ("BP-MLE", belief.prior_samples(1, g, batch=12)[:, 0].double())):
        est, _, _ = mle.update(est, w.double(), before, known)
        mle_err[name] = (est - truth).norm(dim=-1)
    groups = {"all": np.ones(12, dtype=bool), **{f"mode {m}": sub.modes == k for k, m in enumerate(sc.mode_names)}}
    for gname, mask in groups.items():
        if not mask.any():
            continue
        m = torch.as_tensor(mask)
        row = rep["table"][gname]
        assert row["windows"] == int(mask.sum())
        assert row["VAE posterior mean"] == pytest.approx(float(mean_err[m].mean()), rel=1e-12)
        assert row["VAE MAP"] == pytest.approx(float(map_err[m].mean()), rel=1e-12)
        assert row["VAE NLL of truth"] == pytest.approx(float(kde_nll(post, truth)[m].mean()), rel=1e-9)
        for name, err in mle_err.items():
            assert row[name] == pytest.approx(float(err[m].mean()), rel=1e-9)
        assert rep["calibration"]["coverage"][gname] == pytest.approx(coverage(hdr_rank(post, truth), mask))
    with torch.no_grad():
        mu, std = model.encode(w)  # (12, 1): q(z | y) is one Gaussian
        nodes, weights = np.polynomial.hermite_e.hermegauss(80)
        z = mu + std * torch.as_tensor(nodes, dtype=mu.dtype)  # (12, Q)
        exact = (model.decode(z[..., None]).double()[..., 0] * torch.as_tensor(weights / weights.sum())).sum(-1)
    exact_err = (exact - truth[:, 0]).abs()
    se = post[..., 0].std(1) / math.sqrt(post.shape[1])
    assert ((mean_err - exact_err).abs() <= 4 * se).all(), (mean_err, exact_err, se)


def test_report_on_a_few_held_out_windows(tmp_path):
    sc = make_scenario("highway")
    data, _ = generate_dataset(sc, episodes=4, train_episodes=2, seed=5, progress=False)
    path = data.save(tmp_path / "h.npz")
    rep = build_report(str(SHIPPED / "highway.pt"), str(path), windows=12, samples=200, mle_calls=1, is_windows=2, is_samples=64,
                       refine=16)
    row = rep["table"]["all"]
    assert row["windows"] == 12 and all(row[k] is not None for k in ("VAE posterior mean", "VAE MAP", "R-MLE", "BP-MLE"))
    _check_table_against_its_building_blocks(rep, sc, data)
    assert row["refined posterior mean"] >= 0 and 1 <= row["refined median ESS"] <= 16
    rf = rep["refinement"]
    assert rf["proposals"] == 16 and 0 <= rf["coverage"]["all"]["0.50"] <= rf["coverage"]["all"]["0.90"] <= 100
    assert abs(sum(rf["mode_mass"]["all"].values()) - 1) < 1e-9
    assert rep["importance_sampling"]["refined_energy_distance_mean"] >= 0
    assert 0 <= rep["importance_sampling"]["reference_coverage_50"] <= rep["importance_sampling"]["reference_coverage_90"] <= 100
    table_is = rep["importance_sampling"]["posteriors"]
    assert set(table_is) == {"reference (true prior)", "exact under the learned prior", "VAE", "refined"}
    assert table_is["reference (true prior)"]["energy_distance_to_reference"] < 1e-6  # itself
    assert table_is["exact under the learned prior"]["energy_distance_to_learned_prior_exact"] < 1e-6
    assert "blocked (v_ref < v_des)" in rep["table"] or "free (v_ref >= v_des)" in rep["table"]
    assert rep["importance_sampling"]["windows"] == 2
    for r in table_is.values():  # the highway is 1-D: the one marginal is the whole posterior
        assert r["energy_distance_per_coordinate"] == pytest.approx([r["energy_distance_to_reference"]], abs=1e-9)
        by_mode = [v for v in r["energy_distance_by_true_mode"].values() if v is not None]
        assert set(r["energy_distance_by_true_mode"]) == set(sc.mode_names) and by_mode
        assert min(by_mode) - 1e-9 <= r["energy_distance_to_reference"] <= max(by_mode) + 1e-9
    md = markdown(rep)
    assert "ED, windows of true mode slow / fast" in md
    assert "| all | 12 |" in md and "50 % HDR" in md and "true weight" in md and "Refined posterior" in md
    assert "| exact under the learned prior |" in md
    cov = rep["calibration"]["coverage"]["all"]
    assert all(0 <= v <= 100 for v in cov.values()) and list(cov.values()) == sorted(cov.values())
    eps, se = rep["calibration"]["episodes"]["all"], rep["calibration"]["standard_error"]["all"]
    assert 1 <= eps <= 12 and set(se) == {"0.50", "0.90"}
    assert all(v is None if eps == 1 else v >= 0 for v in se.values())
    assert f"| all | 12 | {eps} |" in md
    prior = rep["prior"]
    assert set(prior) == set(sc.mode_names) and abs(sum(r["weight"] for r in prior.values()) - 1) < 1e-9
    assert abs(prior["fast"]["true_mean"][0] - 14) < 0.3  # the true prior's fast mode is 14 m/s
    assert reliability_figure(rep, tmp_path / "cal.png").exists()
    mm = rep["mode_mass"]
    assert mm["all"]["windows"] == 12 and abs(sum(mm["all"]["posterior"].values()) - 1) < 1e-9
    assert abs(sum(mm["all"]["truth"].values()) - 1) < 1e-9 and "posterior mass slow / fast" in md
    assert abs(sum(rep["importance_sampling"][f"reference_mass_{m}"] for m in sc.mode_names) - 1) < 1e-9
    sat = rep["saturation"]
    assert sat["level"] == SATURATED and sat["all"]["windows"] == 12 and 0 <= sat["all"]["saturated_percent"] <= 100
    assert "Decoder saturation" in md
    worst = rep["worst_windows"]  # the 10 of largest error, largest first, from the held-out episodes
    assert len(worst) == 10 and [r["posterior_mean_error"] for r in worst] == sorted((r["posterior_mean_error"] for r in worst), reverse=True)
    assert all(r["episode"] >= 2 and r["heaviest_mode"] in sc.mode_names and 0 < r["heaviest_mode_mass"] <= 1 for r in worst)
    assert worst[0]["posterior_mean_error"] == pytest.approx(max(r["posterior_mean_error"] for r in worst))
    train, val = data.split()
    labels = list(ObservationLayout.of(sc).state_names) + [f"{f} (window)" for f in data.feature_names]
    for r in worst:  # each listed coordinate or feature, and only those, lies outside the training windows' range
        row = np.flatnonzero((val.episode == r["episode"]) & (val.start == r["start"]))
        assert len(row) == 1
        out = np.concatenate([outside_training_range(train.before, val.before[row])[0],
                              features_outside_training_range(train.windows, val.windows[row])[0]])
        assert r["outside_training_range"] == [labels[c] for c in np.flatnonzero(out)]
    assert OUTSIDE in rep["table"] and "outside the training range" in md
    n_out = rep["table"][OUTSIDE]["windows"]
    assert 0 <= n_out <= 12 and (n_out > 0) == (rep["table"][OUTSIDE]["VAE posterior mean"] is not None)
    # the observation model's fit at the truth: the misfitted group is the windows above the threshold
    tf = rep["truth_fit"]
    assert tf["threshold"] > 0 and rep["table"][MISFIT]["windows"] == tf["misfitted_windows"]
    assert all((r["misfit_at_truth"] is None or r["misfit_at_truth"] >= 0) for r in worst) and "misfit at truth" in md
    assert tf["misfitted_windows"] >= sum(r["misfit_at_truth"] is None or r["misfit_at_truth"] > tf["threshold"] for r in worst)
    assert rep["table"]["all"]["VAE median NLL of truth"] is not None and "VAE median NLL of truth" in md


def test_a_report_on_held_out_episodes_takes_the_training_range_from_another_dataset(tmp_path):
    sc = make_scenario("highway")
    train_data, _ = generate_dataset(sc, episodes=2, train_episodes=2, seed=5, progress=False)
    held, _ = generate_dataset(sc, episodes=2, train_episodes=0, seed=6, progress=False)  # every episode held out
    train_path, held_path = train_data.save(tmp_path / "train.npz"), held.save(tmp_path / "held.npz")
    kw = dict(windows=10, samples=100, mle_calls=1, is_windows=0)
    alone = build_report(str(SHIPPED / "highway.pt"), str(held_path), **kw)
    assert OUTSIDE not in alone["table"] and alone["training_dataset"] is None  # no training split, no range
    rep = build_report(str(SHIPPED / "highway.pt"), str(held_path), training_dataset=str(train_path), **kw)
    assert rep["training_dataset"] == str(train_path) and rep["table"]["all"] == alone["table"]["all"]
    labels = list(ObservationLayout.of(sc).state_names) + [f"{f} (window)" for f in held.feature_names]
    for r in rep["worst_windows"]:  # flagged against the other dataset's training windows
        row = np.flatnonzero((held.episode == r["episode"]) & (held.start == r["start"]))
        out = np.concatenate([outside_training_range(train_data.before, held.before[row])[0],
                              features_outside_training_range(train_data.windows, held.windows[row])[0]])
        assert r["outside_training_range"] == [labels[c] for c in np.flatnonzero(out)]
    assert OUTSIDE in rep["table"]
    with pytest.raises(ValueError, match="no training episodes"):
        build_report(str(SHIPPED / "highway.pt"), str(held_path), training_dataset=str(held_path), **kw)


def test_decoder_saturation_is_the_largest_pre_tanh_output_at_the_posterior_mean(highway_vae, highway_data):
    w = torch.as_tensor(highway_data.windows[:5])
    with torch.no_grad():
        highway_vae.decoder[-1].weight.zero_()
        highway_vae.decoder[-1].bias.fill_(-3.0)
    torch.testing.assert_close(decoder_saturation(highway_vae, w), torch.full((5,), 3.0, dtype=torch.float64))


def test_mode_mass_counts_samples_and_weights_by_mode():
    sc = make_scenario("highway")
    theta, _ = sc.sample_parameters(np.random.default_rng(0), 2)
    slow, fast = 6.0, 14.0
    samples = torch.tensor([[[slow], [slow], [fast], [fast]], [[fast], [fast], [fast], [slow]]], dtype=torch.float64)
    mass = mode_mass(sc, samples, theta)
    k_fast = sc.mode_names.index("fast")
    np.testing.assert_allclose(mass[:, k_fast], [0.5, 0.75])
    w = torch.tensor([[0.1, 0.1, 0.4, 0.4], [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
    np.testing.assert_allclose(mode_mass(sc, samples, theta, w)[:, k_fast], [0.8, 0.0])


def test_reference_posterior_weighs_by_the_models_own_observation_model(tmp_path):
    """The reference's weights come from the model's likelihood: its prediction horizon (20
    steps for 15-step windows, not the scenario's 15) and its likelihood variance."""
    from bayes_inverse.inference import load_model
    from bayes_inverse.inference.observation_model import predict_window
    from bayes_inverse.inference.quality.report import importance_posterior

    sc = make_scenario("highway")
    data, _ = generate_dataset(sc, episodes=3, train_episodes=2, seed=6, progress=False)
    model = load_model(SHIPPED / "highway.pt")
    assert model.config.prediction_horizon == 20 != sc.game.horizon
    j = np.array([1, 9])
    cand, w = importance_posterior(model, data, j, 16, np.random.default_rng(0), batch=5)
    for r, i in enumerate(j):
        n = cand.shape[1]
        pred, sol = predict_window(sc, cand[r], torch.as_tensor(data.before[i]).expand(n, -1),
                                   sc.known_parameters(torch.as_tensor(data.theta[i : i + 1])).expand(n, -1), horizon=20)
        err = model.normalize(pred) - model.normalize(torch.as_tensor(data.windows[i]).expand(n, -1, -1).to(pred.dtype))
        assert sol.converged.all()
        expected = torch.softmax(-(err**2).sum((-1, -2)) / (2 * model.config.likelihood_variance), 0)
        torch.testing.assert_close(w[r], expected, rtol=1e-6, atol=1e-12)


def test_a_cached_reference_is_reused_by_models_with_the_same_observation_model(tmp_path, monkeypatch):
    """``--reference-cache``: the second report reads the reference back instead of solving it
    (the same numbers); a model with another observation model gets its own file; a file whose
    stored key is not the report's is refused."""
    import bayes_inverse.inference.quality.report as report
    from bayes_inverse.inference import load_model
    from bayes_inverse.inference.checkpoints import save_model

    sc = make_scenario("highway")
    data, _ = generate_dataset(sc, episodes=3, train_episodes=2, seed=7, progress=False)
    path = str(data.save(tmp_path / "h.npz"))
    cache = tmp_path / "refs"
    kw = dict(windows=6, samples=50, mle_calls=1, is_windows=2, is_samples=16, reference_cache=cache)
    first = build_report(str(SHIPPED / "highway.pt"), path, **kw)
    files = sorted(cache.glob("reference_*.npz"))
    assert len(files) == 1

    def no_solves(*args, **kwargs):
        raise AssertionError("the cached reference should have been read")

    real = report.importance_posterior
    monkeypatch.setattr(report, "importance_posterior", no_solves)
    again = build_report(str(SHIPPED / "highway.pt"), path, **kw)
    assert again["importance_sampling"] == first["importance_sampling"]
    monkeypatch.setattr(report, "importance_posterior", real)
    sharper = load_model(SHIPPED / "highway.pt")
    sharper.config = dataclasses.replace(sharper.config, likelihood_variance=0.1)
    save_model(sharper, tmp_path / "sharper.pt")
    build_report(str(tmp_path / "sharper.pt"), path, **kw)
    assert len(list(cache.glob("reference_*.npz"))) == 2
    np.savez(files[0], key=np.array('{"format": 0}'), samples=np.zeros((2, 16, 1)), weights=np.zeros((2, 16)))
    with pytest.raises(ValueError, match="not the reference of this report"):
        build_report(str(SHIPPED / "highway.pt"), path, **kw)


def test_reference_only_fills_the_cache_a_report_then_reads(tmp_path, monkeypatch):
    """``report --reference-only``: the same draws as a full report's reference, kept in the cache,
    so the report that follows solves no reference game and gives the numbers a report without a
    cache gives."""
    import bayes_inverse.inference.quality.report as report

    sc = make_scenario("highway")
    data, _ = generate_dataset(sc, episodes=3, train_episodes=2, seed=7, progress=False)
    path = str(data.save(tmp_path / "h.npz"))
    model = str(SHIPPED / "highway.pt")
    kw = dict(windows=6, is_windows=2, is_samples=16)
    plain = build_report(model, path, samples=50, mle_calls=1, **kw)
    with pytest.raises(SystemExit):
        report.main(["--model", model, "--dataset", path, "--reference-only"])
    report.main(["--model", model, "--dataset", path, "--reference-only", "--reference-cache", str(tmp_path / "refs"),
                 "--windows", "6", "--is-windows", "2", "--is-samples", "16"])
    assert len(list((tmp_path / "refs").glob("reference_*.npz"))) == 1

    def no_solves(*args, **kwargs):
        raise AssertionError("the cached reference should have been read")

    monkeypatch.setattr(report, "importance_posterior", no_solves)
    cached = build_report(model, path, samples=50, mle_calls=1, reference_cache=tmp_path / "refs", **kw)
    assert cached["importance_sampling"] == plain["importance_sampling"]
    with pytest.raises(ValueError, match="is_windows"):
        report.fill_reference_cache(model, path, tmp_path / "refs", is_windows=0)
