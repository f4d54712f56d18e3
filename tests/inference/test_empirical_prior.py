"""The mixture latent prior (``VAEConfig.latent_prior = "mixture"``), the identity decoder, and
the empirical-Bayes fit of the prior (``inference/empirical_prior.py``)."""
import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch
from bayes_inverse.inference.belief import Belief
from bayes_inverse.inference.checkpoints import load_model, save_model
from bayes_inverse.inference.empirical_prior import (
    EmpiricalPriorConfig,
    box_uniform_log_density,
    draw_candidates,
    em_fit,
    fit_empirical_prior,
    mixture_init_from,
    mixture_of_samples,
)
from bayes_inverse.inference.latent_prior import shared_mixture_log_density
from bayes_inverse.inference.refinement import RefinementConfig, refine_posterior
from bayes_inverse.inference.train import feature_statistics
from bayes_inverse.inference.vae import StructuredVAE, VAEConfig

PRIOR = (torch.log(torch.tensor([0.3, 0.7])), torch.tensor([[-0.8], [0.9]]), torch.tensor([[0.2], [0.3]]))


@pytest.fixture()
def eb_vae(highway, highway_data):
    """A highway VAE with the identity decoder and a two-component mixture prior (PRIOR)."""
    torch.manual_seed(0)
    cfg = VAEConfig(latent_dim=1, decoder="identity", latent_prior="mixture", prior_components=2)
    model = StructuredVAE(highway, cfg, *feature_statistics(highway_data.windows))
    model.set_latent_prior(*PRIOR)
    return model


def test_mixture_prior_density_and_draws(eb_vae):
    z = torch.linspace(-3, 3, 7)[:, None]
    w, m, s = PRIOR[0].exp(), PRIOR[1][:, 0], PRIOR[2][:, 0]
    by_hand = torch.log((w * torch.exp(-0.5 * ((z - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))).sum(-1))
    torch.testing.assert_close(eb_vae.log_prior(z), by_hand)
    g = torch.Generator().manual_seed(0)
    draws = eb_vae.prior_latents(torch.randn(200_000, 1, generator=g), torch.rand(200_000, generator=g))[:, 0]
    low = draws < 0
    assert abs(float(low.double().mean()) - 0.3) < 0.005
    assert abs(float(draws[low].mean()) + 0.8) < 0.005 and abs(float(draws[~low].std()) - 0.3) < 0.005
    # the prior of the hidden parameters is the mixture squashed onto the box (identity decoder)
    theta = Belief(eb_vae).prior_samples(50_000, torch.Generator().manual_seed(1))
    torch.testing.assert_close(eb_vae.latent_of(theta.clamp(eb_vae.box_low + 1e-4, eb_vae.box_high - 1e-4)).mean(),
                               torch.tensor(0.3 * -0.8 + 0.7 * 0.9), atol=0.02, rtol=0)


def test_a_normal_prior_keeps_its_draws_and_density(highway_vae):
    eps = torch.randn(5, 3, 1)
    assert highway_vae.prior_latents(eps) is eps  # the paper's models draw exactly as before
    torch.testing.assert_close(highway_vae.log_prior(eps), (-0.5 * eps**2 - 0.5 * math.log(2 * math.pi)).sum(-1))
    # Belief's prior samples are the decoded N(0, I) draws of the same generator, nothing drawn besides
    g = torch.Generator().manual_seed(4)
    got = Belief(highway_vae).prior_samples(50, g)
    with torch.no_grad():
        want = highway_vae.decode(torch.randn(50, 1, generator=torch.Generator().manual_seed(4)))
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    alone = torch.Generator().manual_seed(4)
    torch.randn(50, 1, generator=alone)
    assert torch.equal(g.get_state(), alone.get_state())


def test_set_latent_prior_rejects_bad_components(eb_vae, highway_vae):
    with pytest.raises(ValueError, match="needs log_weights"):
        eb_vae.set_latent_prior(torch.zeros(3), torch.zeros(3, 1), torch.ones(3, 1))
    with pytest.raises(ValueError, match="sum to 1"):
        eb_vae.set_latent_prior(torch.zeros(2), torch.zeros(2, 1), torch.ones(2, 1))
    with pytest.raises(ValueError, match="stds positive"):
        eb_vae.set_latent_prior(PRIOR[0], PRIOR[1], -PRIOR[2])
    with pytest.raises(ValueError, match="latent_prior 'mixture'"):
        highway_vae.set_latent_prior(*PRIOR)
    with pytest.raises(ValueError, match="one uniform draw"):
        eb_vae.prior_latents(torch.zeros(4, 1))
    torch.testing.assert_close(eb_vae.prior_means, PRIOR[1])  # a refused call changed nothing
    with pytest.raises(ValueError, match="latent_dim must be 1"):
        StructuredVAE(eb_vae.scenario, VAEConfig(latent_dim=3, decoder="identity"))
    with pytest.raises(ValueError, match="free_bits"):
        StructuredVAE(eb_vae.scenario, VAEConfig(latent_dim=1, latent_prior="mixture", free_bits=0.1))


def test_the_elbo_charges_the_mixture_prior(eb_vae, highway_data, batch):
    w, before, known = batch(highway_data, [3, 40, 77])
    eps = torch.randn(3, 1, generator=torch.Generator().manual_seed(2))
    t = eb_vae.elbo(w, before, known, eps=eps)
    mu, std = eb_vae.encode(w)
    z = mu + std * eps
    log_q = (-0.5 * eps**2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
    torch.testing.assert_close(t.kl, (log_q - eb_vae.log_prior(z)).detach())
    torch.testing.assert_close(t.theta_hidden, eb_vae.squash(z).detach())


def test_the_importance_weighted_bound_and_the_mixture_posterior_charge_the_mixture_prior(highway, highway_data, batch):
    """Both bounds' values, written out with the mixture prior's density, from their own samples."""
    w, before, known = batch(highway_data, [3, 40])
    stats = feature_statistics(highway_data.windows)
    for cfg in (VAEConfig(latent_dim=1, decoder="identity", latent_prior="mixture", importance_samples=3),
                VAEConfig(latent_dim=1, decoder="identity", latent_prior="mixture", posterior_components=2)):
        torch.manual_seed(0)
        model = StructuredVAE(highway, cfg, *stats)
        model.set_latent_prior(*PRIOR)
        t = model.elbo(w, before, known, generator=torch.Generator().manual_seed(5))
        z = model.latent_of(t.theta_hidden.clamp(model.box_low + 1e-6, model.box_high - 1e-6))  # the samples, (2, 3 or 2, 1)
        log_w, mu, std = model.encode_mixture(w)
        if cfg.importance_samples > 1:
            log_q = (-0.5 * ((z - mu) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
            torch.testing.assert_close(t.kl, (log_q - model.log_prior(z)).mean(-1).detach(), atol=1e-4, rtol=1e-4)
        else:
            from bayes_inverse.inference.vae import mixture_log_density as q_density

            kl = q_density(z, log_w, mu, std) - model.log_prior(z)
            torch.testing.assert_close(t.kl, (log_w.exp() * kl).sum(-1).detach(), atol=1e-4, rtol=1e-4)
        assert torch.isfinite(t.loss)


def test_saved_and_loaded_the_prior_is_the_same(eb_vae, tmp_path):
    path = save_model(eb_vae, tmp_path / "eb.pt")
    back = load_model(path)
    assert back.config.latent_prior == "mixture" and back.config.decoder == "identity"
    for name in ("prior_log_weights", "prior_means", "prior_stds"):
        torch.testing.assert_close(getattr(back, name), getattr(eb_vae, name))


def test_refinement_targets_the_posterior_under_the_mixture_prior(eb_vae, highway_data, batch):
    """Importance sampling with the mixture prior as target: against quadrature over the 1-d
    latent of ``prior(z) p(y | squash(z))``."""
    idx = [3, 40, 77]
    w, before, known = batch(highway_data, idx)
    z = torch.linspace(-3, 3, 1201, dtype=torch.float64)
    theta = eb_vae.decode(z[:, None].float()).double()
    rep = lambda t: t.repeat_interleave(len(z), 0)  # noqa: E731
    with torch.no_grad():
        pred, sol = eb_vae.predict(theta.repeat(len(idx), 1), rep(before), rep(known))
    assert sol.converged.all()
    err = eb_vae.normalize(pred) - eb_vae.normalize(rep(w).to(pred.dtype))
    log_post = (-(err**2).sum((-1, -2)) / (2 * eb_vae.config.likelihood_variance)).view(len(idx), -1) + eb_vae.log_prior(z[:, None]).double()
    pw = torch.softmax(log_post, -1)
    exact = (pw * theta[:, 0]).sum(-1)
    spread = ((pw * theta[:, 0] ** 2).sum(-1) - exact**2).clamp(min=0).sqrt()
    post = refine_posterior(eb_vae, w, before, known, RefinementConfig(proposals=1024, widen=3.0, prior_share=0.5),
                            generator=torch.Generator().manual_seed(1))
    assert post.converged.all()
    tol = 5 * spread / post.effective_sample_size.sqrt() + 1e-3
    assert ((post.mean()[:, 0] - exact).abs() <= tol).all(), (post.mean(), exact, tol)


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


def test_fit_empirical_prior_sets_a_prior_from_windows(eb_vae, highway_data):
    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=24, candidates=24, rounds=2, iterations=20)
    record = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0))
    assert len(record["rounds"]) == 2 and all(r["converged_percent"] > 95 for r in record["rounds"])
    torch.testing.assert_close(eb_vae.prior_log_weights.exp().sum(), torch.tensor(1.0))
    torch.testing.assert_close(eb_vae.prior_means.double(), torch.tensor(record["prior"]["means"], dtype=torch.float64))
    # the windows' speeds lie in the box's middle: the fit moves the components there from the uniform start
    speeds = eb_vae.decode(eb_vae.prior_means).flatten()
    assert ((speeds > 2) & (speeds < 18)).all(), speeds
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


def test_noisy_windows_carry_the_observation_models_noise(eb_vae, highway_data, monkeypatch):
    """With ``noisy_windows`` the likelihood sees the same windows plus Gaussian noise of the
    observation model's variance in z-scored feature units, drawn afresh each round."""
    import bayes_inverse.inference.empirical_prior as ep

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


def test_candidate_densities_are_the_proposals_sampled():
    """Whatever parts propose (the box's uniform, a fit with its defensive share, per-window
    Gaussians), ``log_r`` is the density the candidates were drawn from: importance weights of
    a known density against it average to 1, and its moments are recovered."""
    cfg = EmpiricalPriorConfig(widen=1.5, defensive=0.2, proposal_share=0.6)
    fit = (torch.log(torch.tensor([0.3, 0.7], dtype=torch.float64)), torch.tensor([[-1.0, 0.5], [1.0, 0.0]], dtype=torch.float64),
           torch.tensor([[0.3, 0.4], [0.5, 0.2]], dtype=torch.float64))
    moments = (torch.tensor([[0.5, -0.5], [-2.0, 1.0]], dtype=torch.float64), torch.tensor([[0.2, 0.3], [0.4, 0.1]], dtype=torch.float64))
    target_mean = torch.tensor([0.3, -0.2], dtype=torch.float64)

    def log_target(z):  # N(target_mean, 0.8^2 I)
        return (-0.5 * ((z - target_mean) / 0.8) ** 2 - math.log(0.8) - 0.5 * math.log(2 * math.pi)).sum(-1)

    for f, mom in ((None, None), (fit, None), (None, moments), (fit, moments)):
        z, log_r = draw_candidates(2, 200_000, 2, cfg, torch.Generator().manual_seed(0), f, mom)
        assert z.shape == (2, 200_000, 2) and log_r.shape == (2, 200_000) and torch.isfinite(log_r).all()
        w = torch.exp(log_target(z) - log_r)
        torch.testing.assert_close(w.mean(1), torch.ones(2, dtype=torch.float64), atol=0.03, rtol=0)
        est = (w[..., None] * z).sum(1) / w.sum(1, keepdim=True)
        torch.testing.assert_close(est, target_mean.expand(2, 2), atol=0.03, rtol=0)
    with pytest.raises(ValueError, match="proposal_share"):
        EmpiricalPriorConfig(proposal_share=1.0)


def test_a_proposal_model_concentrates_the_candidates(eb_vae, highway_data):
    """With the shipped highway VAE proposing most candidates, the first round's effective
    sample size is larger than from the box's uniform proposal, and the fit lands on the same
    speeds."""
    from bayes_inverse.inference import load_pretrained

    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=24, candidates=24, rounds=1, iterations=20)
    start = (eb_vae.prior_log_weights.clone(), eb_vae.prior_means.clone(), eb_vae.prior_stds.clone())
    plain = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0))
    eb_vae.set_latent_prior(*start)
    guided = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0), proposal=load_pretrained("highway"))
    assert guided["rounds"][0]["median_effective_sample_size"] > 2 * plain["rounds"][0]["median_effective_sample_size"]
    speed = lambda rec: float((torch.tensor(rec["prior"]["weights"]) * eb_vae.decode(torch.tensor(rec["prior"]["means"]).float()).flatten()).sum())  # noqa: E731
    assert abs(speed(guided) - speed(plain)) < 1.5


def test_the_encoder_trains_against_the_fixed_prior(eb_vae, highway_data, tmp_path):
    """``train --init <fitted model> --decoder identity --latent-prior mixture --freeze-decoder``:
    the encoder moves, the prior stays; a model of another prior is refused as ``init``."""
    from bayes_inverse.inference.train import TrainConfig, train

    data = highway_data.save(tmp_path / "hw.npz")
    init = save_model(eb_vae, tmp_path / "eb.pt")
    cfg = TrainConfig(str(data), epochs=1, batch_size=64, val_windows=32, lr=3e-3, init=str(init), decoder="identity",
                      latent_prior="mixture", freeze_decoder=True)
    out = train(cfg, tmp_path / "run", progress=False)
    after = load_model(out["model_path"])
    torch.testing.assert_close(after.prior_means, eb_vae.prior_means)
    torch.testing.assert_close(after.prior_stds, eb_vae.prior_stds)
    moved = [not torch.equal(a, b) for a, b in zip(after.encoder.parameters(), eb_vae.encoder.parameters())]
    assert any(moved)
    assert math.isfinite(out["history"][-1]["val_loss"])
    with pytest.raises(ValueError, match="latent_prior"):
        train(TrainConfig(str(data), epochs=1, val_windows=8, init=str(init), decoder="identity"), tmp_path / "bad", progress=False)


def test_the_encoder_can_start_from_another_models(eb_vae, highway_data, tmp_path):
    """``init_encoder``: the prior and decoder from ``init``, the encoder (another posterior head)
    from a second model of the same latent space; mismatched encoders or feature statistics
    are refused."""
    from bayes_inverse.inference.forward_kl import with_posterior_components
    from bayes_inverse.inference.train import TrainConfig, _initialize_from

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


def test_episode_windows_pool_an_episodes_windows(eb_vae, highway_data, monkeypatch):
    """With ``episode_windows = P`` a round takes ``windows`` episodes and ``P`` windows of each,
    spread over the episode (first and last included); every window of an episode sees the same
    candidates, and an episode's log-likelihood is the sum of its windows'."""
    import bayes_inverse.inference.empirical_prior as ep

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
    record = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0), init=PRIOR)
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


def test_saved_candidates_give_the_rounds_fit_again(eb_vae, highway_data, tmp_path):
    """``candidates_out``: each round's candidates, log densities, units and EM start are kept;
    EM on them gives that round's fit again (no solve), and a file missing fields is refused."""
    import bayes_inverse.inference.empirical_prior as ep

    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=4, candidates=5, rounds=2, iterations=3, episode_windows=2)
    record = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0), init=PRIOR, candidates_out=tmp_path)
    for r in range(2):
        c = ep.load_candidates(tmp_path / f"round{r}.npz")
        assert c["z"].shape == (4, 5, 1) and c["rows"].shape == (4, 2)
        assert all(len(set(train.episode[row].tolist())) == 1 for row in c["rows"].numpy())
        start = (c["start_log_weights"], c["start_means"], c["start_stds"])
        fit, _ = ep.em_fit(c["z"], c["log_r"], c["log_lik"], start, cfg.iterations, cfg.std_floor)
        torch.testing.assert_close(fit[1], torch.as_tensor(record["rounds"][r]["means"], dtype=torch.float64))
        torch.testing.assert_close(fit[2], torch.as_tensor(record["rounds"][r]["stds"], dtype=torch.float64))
    np.savez(tmp_path / "bad.npz", z=np.zeros((1, 2, 1)))
    with pytest.raises(ValueError, match="not a round's candidates"):
        ep.load_candidates(tmp_path / "bad.npz")


def test_refit_from_candidates_sets_the_prior_of_fewer_iterations(eb_vae, highway_data, tmp_path):
    """``--from-candidates``: EM on a kept round (no solve) with a chosen number of iterations
    sets that fit as the model's prior; a model of another latent size is refused."""
    import bayes_inverse.inference.empirical_prior as ep

    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=4, candidates=5, rounds=1, iterations=4)
    fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0), init=PRIOR, candidates_out=tmp_path)
    c = ep.load_candidates(tmp_path / "round0.npz")
    expected, _ = ep.em_fit(c["z"], c["log_r"], c["log_lik"], (c["start_log_weights"], c["start_means"], c["start_stds"]), 1, 1e-3)
    record = ep.refit_from_candidates(eb_vae, tmp_path / "round0.npz", 1)
    assert record["iterations"] == 1 and record["episodes"] == 4
    ess = ep.median_effective_sample_size(c["z"], c["log_r"], c["log_lik"], expected)
    assert record["median_effective_sample_size"] == pytest.approx(ess) and 1 <= ess <= 5
    torch.testing.assert_close(eb_vae.prior_stds.double(), expected[2], check_dtype=False)
    torch.testing.assert_close(eb_vae.prior_means.double(), expected[1], check_dtype=False)
    other = dataclasses.replace(eb_vae.config, prior_components=3)
    wide = type(eb_vae)(eb_vae.scenario, other, eb_vae.feature_mean, eb_vae.feature_std)
    with pytest.raises(ValueError, match="components"):
        ep.refit_from_candidates(wide, tmp_path / "round0.npz", 1)
    # the log-likelihoods are the open loop's: a closed-loop model does not refit from them
    assert c["prediction"] == "open_loop"
    closed = type(eb_vae)(eb_vae.scenario, dataclasses.replace(eb_vae.config, prediction="closed_loop"),
                          eb_vae.feature_mean, eb_vae.feature_std)
    with pytest.raises(ValueError, match="open_loop prediction"):
        ep.refit_from_candidates(closed, tmp_path / "round0.npz", 1)
    # a file kept before the prediction was recorded is the open loop's
    with np.load(tmp_path / "round0.npz") as f:
        np.savez(tmp_path / "old.npz", **{k: f[k] for k in f.files if k != "prediction"})
    assert ep.load_candidates(tmp_path / "old.npz")["prediction"] == "open_loop"


def test_refit_pools_shards_of_a_round_and_drops_repeated_units(eb_vae, highway_data, tmp_path):
    """Two shards of one round (same start, separate runs): the refit pools their units, a unit
    both hold counted once; shards from different starts pool from the first one's."""
    import bayes_inverse.inference.empirical_prior as ep

    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=4, candidates=5, rounds=1, iterations=2)
    for seed in (0, 1):
        fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(seed), init=PRIOR, candidates_out=tmp_path / f"s{seed}")
    a, b = (ep.load_candidates(tmp_path / f"s{s}" / "round0.npz") for s in (0, 1))
    rows_a = {tuple(r) for r in a["rows"].tolist()}
    keep_b = torch.as_tensor([tuple(r) not in rows_a for r in b["rows"].tolist()])
    record = ep.refit_from_candidates(eb_vae, [tmp_path / "s0" / "round0.npz", tmp_path / "s1" / "round0.npz"], 2)
    assert record["episodes"] == 4 + int(keep_b.sum()) and record["duplicate_units_dropped"] == int((~keep_b).sum())
    expected, _ = ep.em_fit(torch.cat([a["z"], b["z"][keep_b]]), torch.cat([a["log_r"], b["log_r"][keep_b]]),
                            torch.cat([a["log_lik"], b["log_lik"][keep_b]]),
                            (a["start_log_weights"], a["start_means"], a["start_stds"]), 2, 1e-3)
    torch.testing.assert_close(eb_vae.prior_means.double(), expected[1], check_dtype=False)
    again = ep.refit_from_candidates(eb_vae, [tmp_path / "s0" / "round0.npz"] * 2, 2)
    assert again["episodes"] == 4 and again["duplicate_units_dropped"] == 4
    # a shard proposed from (and started at) another fit pools too: EM starts from the first file's
    other = (PRIOR[0], PRIOR[1] + 0.1, PRIOR[2])
    fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(2), init=other, candidates_out=tmp_path / "s2")
    c = ep.load_candidates(tmp_path / "s2" / "round0.npz")
    keep_c = torch.as_tensor([tuple(r) not in rows_a for r in c["rows"].tolist()])
    mixed = ep.refit_from_candidates(eb_vae, [tmp_path / "s0" / "round0.npz", tmp_path / "s2" / "round0.npz"], 2)
    assert mixed["files_with_another_start"] == 1 and record["files_with_another_start"] == 0
    expected, _ = ep.em_fit(torch.cat([a["z"], c["z"][keep_c]]), torch.cat([a["log_r"], c["log_r"][keep_c]]),
                            torch.cat([a["log_lik"], c["log_lik"][keep_c]]),
                            (a["start_log_weights"], a["start_means"], a["start_stds"]), 2, 1e-3)
    torch.testing.assert_close(eb_vae.prior_means.double(), expected[1], check_dtype=False)


def test_shards_split_the_units_without_overlap(eb_vae, highway_data, tmp_path):
    """``shard = (i, n)``: with one seed, the parts take disjoint units that together are the
    units a single process would take in as many rounds, and draw different candidates."""
    import bayes_inverse.inference.empirical_prior as ep

    train, _ = highway_data.split()
    n_units = len(train)
    cfg = EmpiricalPriorConfig(windows=3, candidates=4, rounds=1, iterations=1)
    rows = []
    for i in range(2):
        part = dataclasses.replace(cfg, shard=(i, 2))
        fit_empirical_prior(eb_vae, train, part, torch.Generator().manual_seed(7), init=PRIOR, candidates_out=tmp_path / f"p{i}")
        rows.append(ep.load_candidates(tmp_path / f"p{i}" / "round0.npz"))
    a, b = ({int(r) for r in c["rows"][:, 0]} for c in rows)
    assert len(a) == len(b) == 3 and not a & b
    fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, windows=n_units), torch.Generator().manual_seed(7), init=PRIOR,
                        candidates_out=tmp_path / "one")
    whole = ep.load_candidates(tmp_path / "one" / "round0.npz")
    order = torch.randperm(n_units, generator=torch.Generator().manual_seed(7)).numpy()
    assert a == set(order[0::2][:3].tolist()) and b == set(order[1::2][:3].tolist())
    assert {int(r) for r in whole["rows"][:, 0]} == set(range(n_units))
    assert not torch.equal(rows[0]["z"], rows[1]["z"])
    for bad in ((2, 2), (-1, 2), (0, 0)):
        with pytest.raises(ValueError, match="shard"):
            EmpiricalPriorConfig(shard=bad)


def test_the_stages_mixture_is_the_density_their_candidates_were_drawn_from():
    """Candidates drawn in stages of different sizes and per-unit Gaussians, weighed against
    ``mixture_log_density_of_stages``: importance weights of a known density average to 1 and
    its mean is recovered; one stage's mixture is that stage's proposal density."""
    from bayes_inverse.inference.prior_proposals import mixture_log_density_of_stages, proposal_log_density, stage_sizes

    cfg = EmpiricalPriorConfig(widen=1.5, defensive=0.2, proposal_share=0.6)
    fit = (torch.log(torch.tensor([0.3, 0.7], dtype=torch.float64)), torch.tensor([[-1.0, 0.5], [1.0, 0.0]], dtype=torch.float64),
           torch.tensor([[0.3, 0.4], [0.5, 0.2]], dtype=torch.float64))
    stages = [None, (torch.tensor([[0.5, -0.5], [-2.0, 1.0]], dtype=torch.float64), torch.tensor([[0.2, 0.3], [0.4, 0.1]], dtype=torch.float64)),
              (torch.tensor([[0.2, -0.1], [0.4, 0.3]], dtype=torch.float64), torch.tensor([[0.1, 0.1], [0.2, 0.3]], dtype=torch.float64))]
    sizes = stage_sizes(300_000, 3)
    assert sizes == [100_000] * 3 and stage_sizes(7, 3) == [3, 2, 2]
    g = torch.Generator().manual_seed(0)
    z = torch.cat([draw_candidates(2, s, 2, cfg, g, fit, m)[0] for s, m in zip([150_000, 100_000, 50_000], stages)], 1)
    log_r = mixture_log_density_of_stages(z, cfg, fit, stages, [150_000, 100_000, 50_000])
    target_mean = torch.tensor([0.3, -0.2], dtype=torch.float64)
    log_target = (-0.5 * ((z - target_mean) / 0.8) ** 2 - math.log(0.8) - 0.5 * math.log(2 * math.pi)).sum(-1)
    w = torch.exp(log_target - log_r)
    torch.testing.assert_close(w.mean(1), torch.ones(2, dtype=torch.float64), atol=0.03, rtol=0)
    torch.testing.assert_close((w[..., None] * z).sum(1) / w.sum(1, keepdim=True), target_mean.expand(2, 2), atol=0.03, rtol=0)
    torch.testing.assert_close(mixture_log_density_of_stages(z[:, :10], cfg, fit, stages[1:2], [10]),
                               proposal_log_density(z[:, :10], cfg, fit, stages[1]))
    with pytest.raises(ValueError, match="stages"):
        stage_sizes(3, 4)
    for bad in (dict(adapt_stages=0), dict(adapt_stages=2.0), dict(candidates=2, adapt_stages=3), dict(adapt_shrink=0.0)):
        with pytest.raises(ValueError, match="adapt_stages"):
            EmpiricalPriorConfig(**bad)


def test_adapted_moments_follow_the_weights_and_shrink_step_by_step():
    """A unit whose weights sit on one candidate gets that candidate as its mean and
    ``adapt_shrink`` times its previous stds; a unit of equal weights the candidates' mean and
    ``proposal_widen`` times their std; a unit with no finite likelihood keeps its stds."""
    from bayes_inverse.inference.prior_proposals import adapted_moments

    cfg = EmpiricalPriorConfig(proposal_widen=1.5, adapt_shrink=0.5)
    z = torch.tensor([[[0.0], [1.0], [2.0]]] * 3, dtype=torch.float64)
    log_r = torch.zeros(3, 3, dtype=torch.float64)
    fit = (torch.zeros(1, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64), torch.full((1, 1), 100.0, dtype=torch.float64))
    ll = torch.tensor([[-1e4, 0.0, -1e4], [0.0, 0.0, 0.0], [-math.inf] * 3], dtype=torch.float64)
    previous = torch.tensor([[0.4], [0.1], [0.3]], dtype=torch.float64)
    mean, std = adapted_moments(z, log_r, ll, fit, previous, cfg)
    torch.testing.assert_close(mean[:, 0], torch.tensor([1.0, 1.0, 1.0], dtype=torch.float64), atol=1e-3, rtol=0)
    torch.testing.assert_close(std[:, 0], torch.tensor([0.2, 1.5 * math.sqrt(2 / 3), 0.3], dtype=torch.float64), atol=1e-3, rtol=0)


def test_adaptive_stages_raise_the_effective_sample_size(eb_vae, highway_data):
    """From the box's uniform proposal on highway windows (sharp posteriors of the desired
    speed), the same number of candidates in three adapted stages gives a larger median
    effective sample size than in one, and a fit that lands on the same speeds; one stage is
    the plain round (its record says one stage of all candidates)."""
    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=16, candidates=24, rounds=1, iterations=20)
    start = (eb_vae.prior_log_weights.clone(), eb_vae.prior_means.clone(), eb_vae.prior_stds.clone())
    plain = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0))
    eb_vae.set_latent_prior(*start)
    staged = fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, adapt_stages=3), torch.Generator().manual_seed(0))
    assert plain["rounds"][0]["stages"] == [24] and staged["rounds"][0]["stages"] == [8, 8, 8]
    ess = lambda rec: rec["rounds"][0]["median_effective_sample_size"]  # noqa: E731
    assert ess(staged) > 1.3 * ess(plain), (ess(plain), ess(staged))
    speed = lambda rec: float((torch.tensor(rec["prior"]["weights"]) * eb_vae.decode(torch.tensor(rec["prior"]["means"]).float()).flatten()).sum())  # noqa: E731
    assert abs(speed(staged) - speed(plain)) < 1.5


def test_a_fit_record_starts_a_fit(tmp_path):
    """``init_from_record``: a fit's JSON record gives its mixture back; records of another
    shape, or without a prior, are refused with what was expected."""
    import json

    from bayes_inverse.inference.empirical_prior import init_from_record

    path = tmp_path / "fit.fit.json"
    path.write_text(json.dumps({"prior": {"weights": [0.3, 0.7], "means": [[-0.8], [0.9]], "stds": [[0.2], [0.3]]}}))
    fit = init_from_record(path, 2, 1)
    for got, want in zip(fit, PRIOR):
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


def test_a_pilot_places_the_proposal_and_stays_out_of_em(eb_vae, highway_data, tmp_path, monkeypatch):
    """Pilot candidates place each unit's first Gaussian: they are scored by the pilot's
    prediction (recorded here; scored by the model's own, cheap, so that the pilot is as good as
    a stage), the round's by the model's, whose configuration stays as it was; the round's
    effective sample size rises above the plain round's with as many candidates, the kept
    candidates are the round's alone, and the record says what the pilot was; bad pilot
    settings are refused."""
    import bayes_inverse.inference.empirical_prior as ep

    seen = []
    real = ep.log_likelihood

    def recording(model, theta_w, windows, before, known, batch, prediction=None):
        seen.append((prediction, theta_w.shape[1]))
        return real(model, theta_w, windows, before, known, batch)

    monkeypatch.setattr(ep, "log_likelihood", recording)
    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=16, candidates=8, rounds=1, iterations=20)
    start = (eb_vae.prior_log_weights.clone(), eb_vae.prior_means.clone(), eb_vae.prior_stds.clone())
    plain = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0))
    assert seen == [(None, 8)]
    eb_vae.set_latent_prior(*start)
    seen.clear()
    piloted = fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, pilot_candidates=24, pilot_stages=3,
                                                                     pilot_prediction="closed_loop"),
                                  torch.Generator().manual_seed(0), candidates_out=tmp_path)
    assert seen == [("closed_loop", 8)] * 3 + [(None, 8)] and eb_vae.config.prediction == "open_loop"
    ess = lambda rec: rec["rounds"][0]["median_effective_sample_size"]  # noqa: E731
    assert ess(piloted) > 1.5 * ess(plain), (ess(plain), ess(piloted))
    assert plain["rounds"][0]["pilot"] is None
    assert piloted["rounds"][0]["pilot"]["candidates"] == 24 and piloted["rounds"][0]["pilot"]["prediction"] == "closed_loop"
    assert ep.load_candidates(tmp_path / "round0.npz")["z"].shape == (16, 8, 1)
    for bad in (dict(pilot_candidates=-1), dict(pilot_candidates=2, pilot_stages=3), dict(pilot_prediction="nope")):
        with pytest.raises(ValueError, match="pilot"):
            EmpiricalPriorConfig(**bad)


@pytest.mark.parametrize("density", ["mixture", "own"])
def test_staged_candidates_estimate_the_marginal_likelihood(density):
    """``staged_candidates`` with a known sharp likelihood (1-D, N(z; c, 0.05) per unit, the
    box's uniform prior): its densities are the stages' mixture of the moments it returns (or
    each stage's own), and the per-unit marginal likelihood estimate averages to the truth
    (the mixture's within its small bias, the own densities' without one); a first stage of one
    candidate adapts too."""
    from bayes_inverse.inference.prior_proposals import (
        box_uniform_log_density,
        mixture_log_density_of_stages,
        staged_candidates,
    )

    n, sizes = 40_000, [8, 8, 8]
    cfg = EmpiricalPriorConfig(candidates=24, adapt_stages=3, stage_density=density)
    c = torch.rand(n, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 1.6 - 0.8

    def likelihood_of(c):
        return lambda z: -0.5 * ((z[..., 0] - c[:, None]) / 0.05) ** 2 - math.log(0.05 * math.sqrt(2 * math.pi))

    z, log_r, ll, moments = staged_candidates(n, sizes, 1, cfg, torch.Generator().manual_seed(1), None, None, likelihood_of(c))
    assert z.shape == (n, 24, 1) and ll.shape == log_r.shape == (n, 24) and len(moments) == 3 and moments[0] is None
    if density == "mixture":
        torch.testing.assert_close(log_r, mixture_log_density_of_stages(z, cfg, None, moments, sizes))
    est = torch.exp(box_uniform_log_density(z) + ll - log_r).mean(1)
    t = torch.linspace(-8, 8, 801, dtype=torch.float64)
    prior_at = torch.exp(box_uniform_log_density((c[:, None] + 0.05 * t)[..., None]))
    truth = torch.trapezoid(prior_at * torch.exp(-0.5 * t**2) / math.sqrt(2 * math.pi), t, dim=-1)  # int pi(z) N(z; c, 0.05) dz
    ratio = float(est.mean() / truth.mean())
    assert abs(ratio - 1) < (0.05 if density == "mixture" else 0.02), ratio
    z1, log_r1, _, m1 = staged_candidates(5, [1, 3], 1, cfg, torch.Generator().manual_seed(2), None, None, likelihood_of(c[:5]))
    assert torch.isfinite(log_r1).all() and torch.isfinite(m1[1][1]).all()


def test_merging_repeated_units_pools_their_candidates(eb_vae, highway_data, tmp_path):
    """``merge_repeated``: a unit two files hold keeps both files' candidates (each under its own
    proposal density), a unit one file holds is padded with weight-0 candidates; the fit is EM's
    on exactly those candidates."""
    import math

    import bayes_inverse.inference.empirical_prior as ep

    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=len(train), candidates=4, rounds=1, iterations=1)
    fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(1), init=PRIOR, candidates_out=tmp_path / "a")
    fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, windows=3, candidates=2), torch.Generator().manual_seed(2),
                        init=PRIOR, candidates_out=tmp_path / "b")
    a, b = (ep.load_candidates(tmp_path / x / "round0.npz") for x in "ab")
    record = ep.refit_from_candidates(eb_vae, [tmp_path / "a" / "round0.npz", tmp_path / "b" / "round0.npz"], 3, merge_repeated=True)
    assert record["episodes"] == len(train) and record["repeated_units_merged"] == 3 and record["candidates"] == 6
    where = {tuple(r): n for n, r in enumerate(b["rows"].tolist())}
    z, log_r, ll = [], [], []
    for n, r in enumerate(a["rows"].tolist()):
        m = where.get(tuple(r))
        extra = (b["z"][m], b["log_r"][m], b["log_lik"][m]) if m is not None else \
            (torch.zeros(2, 1, dtype=torch.float64), torch.zeros(2, dtype=torch.float64), torch.full((2,), -math.inf, dtype=torch.float64))
        z.append(torch.cat([a["z"][n], extra[0]]))
        log_r.append(torch.cat([a["log_r"][n], extra[1]]))
        ll.append(torch.cat([a["log_lik"][n], extra[2]]))
    expected, _ = ep.em_fit(torch.stack(z), torch.stack(log_r), torch.stack(ll),
                            (a["start_log_weights"], a["start_means"], a["start_stds"]), 3, 1e-3)
    torch.testing.assert_close(eb_vae.prior_means.double(), expected[1], check_dtype=False)
    with pytest.raises(ValueError, match="merge-repeated"):
        ep.refit_from_candidates(eb_vae, [tmp_path / "a" / "round0.npz", tmp_path / "b" / "round0.npz"], 3)
