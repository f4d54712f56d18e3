"""The empirical-Bayes fit of the mixture prior (``inference/empirical_prior.py``): EM, the fit
from windows and episodes, its starts, and the encoder trained against the fitted prior."""
import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch
from bayes_inverse.inference.belief import Belief
from bayes_inverse.inference.checkpoints import load_model, save_model
from bayes_inverse.inference.empirical_bayes.empirical_prior import (
    EmpiricalPriorConfig,
    box_uniform_log_density,
    em_fit,
    fit_empirical_prior,
    fit_windows,
    load_candidates,
    mixture_init_from,
    mixture_of_samples,
)
from bayes_inverse.inference.latent_prior import shared_mixture_log_density
from bayes_inverse.inference.vae import StructuredVAE, VAEConfig


def test_em_recovers_a_known_prior():
    """Windows observed as ``y = theta + N(0, 0.1^2)`` of a known two-mode prior; EM on the
    importance-sampling estimate from a wide proposal recovers weights, means and stds."""
    g = torch.Generator().manual_seed(0)
    N, S = 3000, 200
    k = (torch.rand(N, generator=g) < 0.35).long()  # component 1 with probability 0.35
    mean, std = torch.tensor([[-1.0, 0.5], [1.0, -0.5]], dtype=torch.float64), torch.tensor([[0.3, 0.2], [0.2, 0.4]], dtype=torch.float64)
    theta = mean[k] + std[k] * torch.randn(N, 2, generator=g, dtype=torch.float64)
    y = theta + 0.1 * torch.randn(N, 2, generator=g, dtype=torch.float64)
    cand = 2.0 * torch.randn(N, S, 2, generator=g, dtype=torch.float64)
    log_r = (-0.5 * (cand / 2) ** 2 - math.log(2) - 0.5 * math.log(2 * math.pi)).sum(-1)
    log_lik = -((cand - y[:, None]) ** 2).sum(-1) / (2 * 0.01)
    log_lik[0, :5] = -math.inf  # failed solves weigh nothing
    init = (torch.log(torch.tensor([0.5, 0.5], dtype=torch.float64)), torch.tensor([[-0.5, 0.0], [0.5, 0.0]], dtype=torch.float64),
            torch.ones(2, 2, dtype=torch.float64))
    (lw, m, s), trace = em_fit(cand, log_r, log_lik, init, 100, 1e-3)
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(trace))  # EM never lowers its objective
    order = m[:, 0].argsort()
    torch.testing.assert_close(lw.exp()[order], torch.tensor([0.65, 0.35], dtype=torch.float64), atol=0.03, rtol=0)
    torch.testing.assert_close(m[order], mean, atol=0.05, rtol=0)
    torch.testing.assert_close(s[order], std, atol=0.05, rtol=0)
    # the box's uniform proposal of round 0 is a density on the latent line
    zz = torch.linspace(-12, 12, 20001, dtype=torch.float64)[:, None]
    assert abs(float(box_uniform_log_density(zz).exp().sum() * (zz[1] - zz[0])) - 1) < 1e-4
    torch.testing.assert_close(shared_mixture_log_density(zz[:3], lw, m[:, :1], s[:, :1]).exp(),
                               (lw.exp() * torch.exp(-0.5 * ((zz[:3] - m[:, 0]) / s[:, 0]) ** 2) / (s[:, 0] * math.sqrt(2 * math.pi))).sum(-1))


def test_fit_empirical_prior_sets_a_prior_from_windows(eb_vae, highway_data, same_modes):
    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=24, candidates=24, rounds=2, iterations=20)
    record = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0))
    assert len(record["rounds"]) == 2 and all(r["converged_percent"] > 95 for r in record["rounds"])
    torch.testing.assert_close(eb_vae.prior_log_weights.exp().sum(), torch.tensor(1.0))
    torch.testing.assert_close(eb_vae.prior_means.double(), torch.tensor(record["prior"]["means"], dtype=torch.float64))
    # from the box's uniform start the fit finds both modes of the training episodes' humans:
    # each weight within two standard errors of a share over the fit's windows of the episodes'
    # own share, each centre within three standard errors of a mode's mean (the scenario's
    # spread 1 m/s over its episodes) of the scenario's centre (6 and 14 m/s)
    w, c = same_modes.modes(eb_vae, record)
    ep = np.unique(train.episode, return_index=True)[1]
    n = np.bincount(train.modes[ep], minlength=2)  # training episodes per mode (0: slow, 1: fast)
    share = torch.tensor(n / n.sum(), dtype=torch.float64)
    assert ((w - share).abs() <= 2 * torch.sqrt(share * (1 - share) / cfg.windows)).all(), (w, share)
    cfg_hw = eb_vae.scenario.settings
    centres = torch.tensor([cfg_hw.slow_mode, cfg_hw.fast_mode], dtype=torch.float64) * cfg_hw.max_speed
    assert ((c - centres).abs() <= 3 * cfg_hw.mode_std / torch.sqrt(torch.tensor(n, dtype=torch.float64))).all(), (c, centres)
    # continuing from a given prior: round 0 proposes from it (no uniform start)
    again = fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, rounds=1), torch.Generator().manual_seed(1),
                                init=(eb_vae.prior_log_weights, eb_vae.prior_means, eb_vae.prior_stds))
    assert again["rounds"][0]["median_effective_sample_size"] > record["rounds"][0]["median_effective_sample_size"]
    with pytest.raises(ValueError, match="init must be"):
        fit_empirical_prior(eb_vae, train, cfg, init=(torch.zeros(3), torch.zeros(3, 1), torch.ones(3, 1)))
    with pytest.raises(ValueError, match="identity"):
        fit_empirical_prior(StructuredVAE(eb_vae.scenario, VAEConfig(latent_dim=1)), train, cfg)
    with pytest.raises(ValueError, match="defensive"):
        EmpiricalPriorConfig(defensive=1.0)


def test_a_fit_on_late_windows_uses_those_only(eb_vae, highway_data):
    train, _ = highway_data.split()
    late = int(train.start.max()) - 3
    cfg = EmpiricalPriorConfig(windows=12, candidates=8, rounds=2, iterations=5, min_start=late)
    record = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0))
    for r in record["rounds"]:
        assert r["windows"] == 12 and r["window_starts"][0] >= late, r
    assert record["config"]["min_start"] == late
    with pytest.raises(ValueError, match="no window starts at step"):
        fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, min_start=int(train.start.max()) + 1))
    with pytest.raises(ValueError, match="min_start"):
        EmpiricalPriorConfig(min_start=-1)
    kept = fit_windows(train, late)  # the windows whose rows the fit's candidate files index
    assert fit_windows(train, 0) is train and len(kept) == (train.start >= late).sum() > 0
    np.testing.assert_array_equal(kept.windows, train.windows[train.start >= late])


def test_noisy_windows_carry_the_observation_models_noise(eb_vae, highway_data, monkeypatch):
    """With ``noisy_windows`` the likelihood sees the same windows plus Gaussian noise of the
    observation model's variance in z-scored feature units, drawn afresh each round."""
    import bayes_inverse.inference.empirical_bayes.empirical_prior as ep

    seen = []
    real = ep.log_likelihood

    def spy(model, theta_h, windows, *args, **kwargs):
        seen.append(windows.clone())
        return real(model, theta_h, windows, *args, **kwargs)

    monkeypatch.setattr(ep, "log_likelihood", spy)
    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=64, candidates=2, rounds=2, iterations=2)
    fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0))
    fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, noisy_windows=True), torch.Generator().manual_seed(0))
    clean, noisy = seen[:2], seen[2:]
    std = eb_vae.feature_std.double()
    for c, n in zip(clean, noisy):  # the same rows (the RNG draws the noise after the windows and candidates)
        e = (n - c) / std
        assert c.shape == (64, *train.windows.shape[1:])
        assert abs(float(e.mean())) < 0.05 and abs(float(e.var()) / eb_vae.config.likelihood_variance - 1) < 0.15
    assert not torch.allclose(noisy[0] - clean[0], noisy[1] - clean[1])


def test_a_fit_starts_from_another_models_prior(eb_vae, highway_vae):
    """``mixture_of_samples`` recovers a mixture from its draws; ``mixture_init_from`` passes a
    matching mixture through and otherwise fits one to the source prior's samples, in the
    target's latent space (the source here: the highway VAE with an MLP decoder)."""
    g = torch.Generator().manual_seed(0)
    n = 20000
    k = (torch.rand(n, generator=g) < 0.3).long()
    mean, std = torch.tensor([[1.0, -1.0], [-1.0, 2.0]], dtype=torch.float64), torch.tensor([[0.3, 0.2], [0.5, 0.4]], dtype=torch.float64)
    z = mean[k] + std[k] * torch.randn(n, 2, generator=g, dtype=torch.float64)
    lw, m, s = mixture_of_samples(z, 2, generator=g)
    order = m[:, 0].argsort(descending=True)
    torch.testing.assert_close(lw.exp()[order], torch.tensor([0.7, 0.3], dtype=torch.float64), atol=0.02, rtol=0)
    torch.testing.assert_close(m[order], mean, atol=0.03, rtol=0)
    torch.testing.assert_close(s[order], std, atol=0.03, rtol=0)
    with pytest.raises(ValueError, match="n >= 2 k"):
        mixture_of_samples(z[:3], 2)

    same = mixture_init_from(eb_vae, eb_vae, 2)
    torch.testing.assert_close(same[1], eb_vae.prior_means.double())
    lw, m, s = mixture_init_from(highway_vae, eb_vae, 2, generator=torch.Generator().manual_seed(1))
    assert lw.shape == (2,) and m.shape == s.shape == (2, 1) and torch.isfinite(m).all() and (s > 0).all()
    # the fitted mixture squashed onto the box has the source prior's mean speed
    src = Belief(highway_vae).prior_samples(20000, torch.Generator().manual_seed(2)).double()
    eb_vae.set_latent_prior(lw, m, s)
    fitted = Belief(eb_vae).prior_samples(20000, torch.Generator().manual_seed(3)).double()
    assert abs(float(src.mean() - fitted.mean())) < 0.05 * float(eb_vae.box_high - eb_vae.box_low)


def test_the_encoder_trains_against_the_fixed_prior(eb_vae, highway_data, tmp_path):
    """``train --init <fitted model> --decoder identity --latent-prior mixture --freeze-decoder``:
    the encoder moves, the prior stays; a model of another prior is refused as ``init``."""
    from bayes_inverse.inference.training.train import TrainConfig, train

    data = highway_data.save(tmp_path / "hw.npz")
    init = save_model(eb_vae, tmp_path / "eb.pt")
    cfg = TrainConfig(str(data), epochs=2, batch_size=64, val_windows=32, lr=3e-3, init=str(init),
                      vae={"decoder": "identity", "latent_prior": "mixture"}, freeze_decoder=True)
    out = train(cfg, tmp_path / "run", progress=False)
    after = load_model(out["model_path"])
    torch.testing.assert_close(after.prior_means, eb_vae.prior_means)
    torch.testing.assert_close(after.prior_stds, eb_vae.prior_stds)
    moved = [not torch.equal(a, b) for a, b in zip(after.encoder.parameters(), eb_vae.encoder.parameters())]
    assert any(moved)
    h = out["history"]
    assert h[-1]["val_loss"] < h[0]["val_loss"] and h[-1]["val_unconverged"] == 0  # the encoder learns
    with pytest.raises(ValueError, match="latent_prior"):
        train(TrainConfig(str(data), epochs=1, val_windows=8, init=str(init), vae={"decoder": "identity"}), tmp_path / "bad", progress=False)


def test_the_encoder_can_start_from_another_models(eb_vae, highway_data, tmp_path):
    """``init_encoder``: the prior and decoder from ``init``, the encoder (another posterior head)
    from a second model of the same latent space; mismatched encoders or feature statistics
    are refused."""
    from bayes_inverse.inference.training.forward_kl import with_posterior_components
    from bayes_inverse.inference.training.train import TrainConfig, _initialize_from

    init = save_model(eb_vae, tmp_path / "eb.pt")
    two = with_posterior_components(eb_vae, 2)
    two.set_latent_prior(torch.log(torch.tensor([0.5, 0.5])), torch.tensor([[0.0], [1.0]]), torch.tensor([[1.0], [1.0]]))
    enc = save_model(two, tmp_path / "enc.pt")
    model = StructuredVAE(eb_vae.scenario, dataclasses.replace(eb_vae.config, posterior_components=2),
                          eb_vae.feature_mean, eb_vae.feature_std)
    _initialize_from(model, str(init), str(enc))
    for a, b in zip(model.encoder.parameters(), two.encoder.parameters()):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(model.prior_means, eb_vae.prior_means)  # the prior is init's, not the encoder model's
    torch.testing.assert_close(model.prior_stds, eb_vae.prior_stds)
    with pytest.raises(ValueError, match=r"init_encoder model .* posterior_components=1"):
        _initialize_from(model, str(init), str(init))
    other = with_posterior_components(eb_vae, 2)
    other.feature_std.mul_(2)
    with pytest.raises(ValueError, match="other feature statistics"):
        _initialize_from(model, str(init), str(save_model(other, tmp_path / "other.pt")))
    with pytest.raises(ValueError, match="init_encoder needs init"):
        TrainConfig(str(tmp_path / "d.npz"), init_encoder=str(enc))


def test_episode_windows_pool_an_episodes_windows(eb_vae, highway_data, monkeypatch, eb_prior):
    """With ``episode_windows = P`` a round takes ``windows`` episodes and ``P`` windows of each,
    spread over the episode (first and last included); every window of an episode sees the same
    candidates, and an episode's log-likelihood is the sum of its windows'."""
    import bayes_inverse.inference.empirical_bayes.empirical_prior as ep

    train, _ = highway_data.split()
    rows = ep.episode_window_rows(train, 3)
    assert rows.shape == (len(set(train.episode.tolist())), 3)
    for r in rows:
        assert len(set(train.episode[r].tolist())) == 1
        starts = train.start[train.episode == train.episode[r[0]]]
        assert train.start[r[0]] == starts.min() and train.start[r[-1]] == starts.max()
        assert (train.start[r[1:]] > train.start[r[:-1]]).all()
    with pytest.raises(ValueError, match="fewer than episode_windows"):
        ep.episode_window_rows(train, 10_000)
    with pytest.raises(ValueError, match="episode_windows"):
        EmpiricalPriorConfig(episode_windows=-1)

    seen = {}
    real = ep.log_likelihood

    def spy(model, theta_h, windows, before, known, batch, prediction=None):
        out = real(model, theta_h, windows, before, known, batch, prediction=prediction)
        seen.update(theta=theta_h, windows=windows, ll=out)
        return out

    captured = {}
    real_em = ep.em_fit

    def spy_em(cand, log_r, log_lik, *args):
        captured.update(cand=cand, ll=log_lik)
        return real_em(cand, log_r, log_lik, *args)

    monkeypatch.setattr(ep, "log_likelihood", spy)
    monkeypatch.setattr(ep, "em_fit", spy_em)
    cfg = EmpiricalPriorConfig(windows=4, candidates=5, rounds=1, iterations=3, episode_windows=3)
    record = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0), init=eb_prior)
    assert record["rounds"][0]["windows"] == 12 and record["rounds"][0]["episodes"] == 4
    theta, ll = seen["theta"].view(4, 3, 5, -1), seen["ll"].view(4, 3, 5)
    torch.testing.assert_close(theta, theta[:, :1].expand_as(theta))  # one candidate set per episode
    torch.testing.assert_close(captured["ll"], ll.sum(1))
    assert captured["cand"].shape == (4, 5, 1)
    # the windows of a unit are one episode's, three different ones
    match = (torch.as_tensor(train.windows)[:, None].double() == seen["windows"][None]).flatten(2).all(-1)
    src = match.double().argmax(0).numpy()
    assert match.any(0).all()
    eps = train.episode[src].reshape(4, 3)
    assert (eps == eps[:, :1]).all() and len(set(eps[:, 0].tolist())) == 4


def test_a_fit_record_starts_a_fit(tmp_path, eb_prior):
    """``init_from_record``: a fit's JSON record gives its mixture back; records of another
    shape, or without a prior, are refused with what was expected."""
    import json

    from bayes_inverse.inference.empirical_bayes.empirical_prior import init_from_record

    path = tmp_path / "fit.fit.json"
    path.write_text(json.dumps({"prior": {"weights": [0.3, 0.7], "means": [[-0.8], [0.9]], "stds": [[0.2], [0.3]]}}))
    fit = init_from_record(path, 2, 1)
    for got, want in zip(fit, eb_prior):
        torch.testing.assert_close(got, want.double())
    with pytest.raises(ValueError, match=r"expected \(3,\)"):
        init_from_record(path, 3, 1)
    path.write_text(json.dumps({"rounds": []}))
    with pytest.raises(ValueError, match="not a fit record"):
        init_from_record(path, 2, 1)
    for bad in ({"weights": [0.3, 0.6], "means": [[0.0], [1.0]], "stds": [[0.2], [0.3]]},
                {"weights": [0.3, 0.7], "means": [[0.0], [1.0]], "stds": [[0.2], [0.0]]}):
        path.write_text(json.dumps({"prior": bad}))
        with pytest.raises(ValueError, match="positive weights summing to 1"):
            init_from_record(path, 2, 1)


def test_predict_takes_another_prediction_for_one_call(eb_vae, highway_data, batch):
    """``predict(prediction=...)``: the closed-loop rollout for this call (the model stays
    open-loop), and an unknown prediction is refused with the known ones."""
    from bayes_inverse.inference.observation_model import rollout_window

    w, before, known = batch(highway_data, np.arange(3))
    theta = eb_vae.decode(torch.zeros(3, 1))
    y, _ = eb_vae.predict(theta, before, known, prediction="closed_loop")
    torch.testing.assert_close(y, rollout_window(eb_vae.scenario, theta, before, known)[0])
    assert eb_vae.config.prediction == "open_loop"
    with pytest.raises(ValueError, match="prediction must be one of"):
        eb_vae.predict(theta, before, known, prediction="nope")


def test_skip_units_takes_the_units_a_shorter_fit_did_not_reach(eb_vae, highway_data, tmp_path):
    """With the same seed and shard, a fit skipping ``windows`` units takes the units of a
    two-round fit's second round; a negative skip is refused."""
    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=3, candidates=4, rounds=2, iterations=2, episode_windows=2, shard=(0, 1))
    start = (eb_vae.prior_log_weights.clone(), eb_vae.prior_means.clone(), eb_vae.prior_stds.clone())
    fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(4), candidates_out=tmp_path / "two")
    eb_vae.set_latent_prior(*start)
    fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, rounds=1, skip_units=3), torch.Generator().manual_seed(4),
                        candidates_out=tmp_path / "skip")
    second = load_candidates(tmp_path / "two" / "round1.npz")["rows"]
    skipped = load_candidates(tmp_path / "skip" / "round0.npz")["rows"]
    np.testing.assert_array_equal(np.asarray(skipped), np.asarray(second))
    assert not set(map(tuple, np.asarray(skipped).tolist())) & set(map(tuple, np.asarray(load_candidates(tmp_path / "two" / "round0.npz")["rows"]).tolist()))
    with pytest.raises(ValueError, match="skip_units must be"):
        EmpiricalPriorConfig(skip_units=-1)
