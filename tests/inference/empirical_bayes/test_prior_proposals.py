"""The empirical-Bayes fit's proposals (``inference/prior_proposals.py``): their densities, the
adapted stages, the pilot, the episode proposals of a proposal model."""
import dataclasses
import math

import numpy as np
import pytest
import torch
from bayes_inverse.inference.empirical_bayes.empirical_prior import (
    EmpiricalPriorConfig,
    draw_candidates,
    episode_moments,
    fit_empirical_prior,
)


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


def test_a_proposal_model_concentrates_the_candidates(eb_vae, highway_data, same_modes):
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
    same_modes(eb_vae, guided, plain, cfg.windows)


def test_the_stages_mixture_is_the_density_their_candidates_were_drawn_from():
    """Candidates drawn in stages of different sizes and per-unit Gaussians, weighed against
    ``mixture_log_density_of_stages``: importance weights of a known density average to 1 and
    its mean is recovered; one stage's mixture is that stage's proposal density."""
    from bayes_inverse.inference.empirical_bayes.prior_proposals import (
        mixture_log_density_of_stages,
        proposal_log_density,
        stage_sizes,
    )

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
    from bayes_inverse.inference.empirical_bayes.prior_proposals import adapted_moments

    cfg = EmpiricalPriorConfig(proposal_widen=1.5, adapt_shrink=0.5)
    z = torch.tensor([[[0.0], [1.0], [2.0]]] * 3, dtype=torch.float64)
    log_r = torch.zeros(3, 3, dtype=torch.float64)
    fit = (torch.zeros(1, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64), torch.full((1, 1), 100.0, dtype=torch.float64))
    ll = torch.tensor([[-1e4, 0.0, -1e4], [0.0, 0.0, 0.0], [-math.inf] * 3], dtype=torch.float64)
    previous = torch.tensor([[0.4], [0.1], [0.3]], dtype=torch.float64)
    mean, std = adapted_moments(z, log_r, ll, fit, previous, cfg)
    torch.testing.assert_close(mean[:, 0], torch.tensor([1.0, 1.0, 1.0], dtype=torch.float64), atol=1e-3, rtol=0)
    torch.testing.assert_close(std[:, 0], torch.tensor([0.2, 1.5 * math.sqrt(2 / 3), 0.3], dtype=torch.float64), atol=1e-3, rtol=0)


def test_adaptive_stages_raise_the_effective_sample_size(eb_vae, highway_data, same_modes):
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
    same_modes(eb_vae, staged, plain, cfg.windows)


def test_a_pilot_places_the_proposal_and_stays_out_of_em(eb_vae, highway_data, tmp_path, monkeypatch):
    """Pilot candidates place each unit's first Gaussian: they are scored by the pilot's
    prediction (recorded here; scored by the model's own, cheap, so that the pilot is as good as
    a stage), the round's by the model's, whose configuration stays as it was; the round's
    effective sample size rises above the plain round's with as many candidates, the kept
    candidates are the round's alone, and the record says what the pilot was; bad pilot
    settings are refused."""
    import bayes_inverse.inference.empirical_bayes.empirical_prior as ep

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
    from bayes_inverse.inference.empirical_bayes.prior_proposals import (
        box_uniform_log_density,
        mixture_log_density_of_stages,
        staged_candidates,
    )

    n, sizes = 40_000, [8, 8, 8]
    cfg = EmpiricalPriorConfig(candidates=24, adapt_stages=3, stage_density=density)
    c = torch.rand(n, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 1.6 - 0.8

    def likelihood_of(c):
        return lambda z: -0.5 * ((z[..., 0] - c[:, None]) / 0.05) ** 2 - math.log(0.05 * math.sqrt(2 * math.pi))

    z, log_r, ll, moments, _ = staged_candidates(n, sizes, 1, cfg, torch.Generator().manual_seed(1), None, None, likelihood_of(c))
    assert z.shape == (n, 24, 1) and ll.shape == log_r.shape == (n, 24) and len(moments) == 3 and moments[0] is None
    if density == "mixture":
        torch.testing.assert_close(log_r, mixture_log_density_of_stages(z, cfg, None, moments, sizes))
    est = torch.exp(box_uniform_log_density(z) + ll - log_r).mean(1)
    t = torch.linspace(-8, 8, 801, dtype=torch.float64)
    prior_at = torch.exp(box_uniform_log_density((c[:, None] + 0.05 * t)[..., None]))
    truth = torch.trapezoid(prior_at * torch.exp(-0.5 * t**2) / math.sqrt(2 * math.pi), t, dim=-1)  # int pi(z) N(z; c, 0.05) dz
    ratio = float(est.mean() / truth.mean())
    assert abs(ratio - 1) < (0.05 if density == "mixture" else 0.02), ratio
    z1, log_r1, _, m1, _ = staged_candidates(5, [1, 3], 1, cfg, torch.Generator().manual_seed(2), None, None, likelihood_of(c[:5]))
    assert torch.isfinite(log_r1).all() and torch.isfinite(m1[1][1]).all()


def test_episode_moments_pick_the_narrowest_window_or_multiply_them():
    """An episode's proposal from its windows' Gaussians: the narrowest one's, or their product,
    whose density is the windows' densities multiplied and normalized (checked on a grid)."""
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(3, 4, 2, generator=g, dtype=torch.float64)
    std = 0.2 + torch.rand(3, 4, 2, generator=g, dtype=torch.float64)
    m, s = episode_moments(mean, std, "narrowest")
    i = std.log().sum(-1).argmin(-1)
    torch.testing.assert_close(m, mean[torch.arange(3), i])
    torch.testing.assert_close(s, std[torch.arange(3), i])
    m, s = episode_moments(mean, std, "product")
    x = torch.linspace(-6, 6, 4001, dtype=torch.float64)
    for e in range(3):
        for d in range(2):
            log_p = torch.distributions.Normal(mean[e, :, d, None], std[e, :, d, None]).log_prob(x).sum(0)
            p = torch.softmax(log_p, 0)
            mu = (p * x).sum()
            torch.testing.assert_close(mu, m[e, d], atol=1e-6, rtol=0)
            torch.testing.assert_close(((p * (x - mu) ** 2).sum()).sqrt(), s[e, d], atol=1e-5, rtol=0)
    assert (s <= std.amin(1) + 1e-12).all()  # never wider than its narrowest window in any coordinate
    with pytest.raises(ValueError, match="how must be one of"):
        episode_moments(mean, std, "widest")
    with pytest.raises(ValueError, match="episodes, windows, h"):
        episode_moments(mean[0], std[0])
    with pytest.raises(ValueError, match="episode_proposal must be one of"):
        EmpiricalPriorConfig(episode_proposal="widest")


def test_player_blocks_pair_each_players_parameters_with_its_features():
    """``player_blocks``: per human its hidden coordinates and its observed columns; the robot's
    features belong to no block."""
    from bayes_inverse.envs import make_scenario
    from bayes_inverse.inference.empirical_bayes.prior_proposals import player_blocks

    assert player_blocks(make_scenario("intersection4")) == ([[0, 1], [2, 3], [4, 5]], [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    assert player_blocks(make_scenario("intersection")) == ([[0, 1]], [[1, 2, 3]])
    assert player_blocks(make_scenario("highway")) == ([[0]], [[1]])


def test_block_adaptation_follows_each_blocks_own_likelihood():
    """Two blocks of one coordinate each, whose likelihood parts peak at different candidates:
    the joint weights sit on a candidate good in neither alone, while each block's mean goes to
    its own part's best candidate (and takes its weights' spread); a coordinate in no block keeps
    the joint weights' moments; wrong part shapes are refused."""
    from bayes_inverse.inference.empirical_bayes.prior_proposals import adapted_moments

    cfg = EmpiricalPriorConfig(proposal_widen=1.0, adapt_shrink=1e-3)
    z = torch.tensor([[[0.0, 0.0, 5.0], [1.0, 3.0, 6.0], [2.0, 1.0, 7.0]]], dtype=torch.float64)  # (1, 3 candidates, 3)
    log_r = torch.zeros(1, 3, dtype=torch.float64)
    fit = (torch.zeros(1, dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64), torch.full((1, 3), 100.0, dtype=torch.float64))
    parts = torch.tensor([[[0.0, -50.0], [-50.0, -50.0], [-50.0, 0.0]]], dtype=torch.float64)  # block 0 best at 0, block 1 at 2
    ll = torch.tensor([[-60.0, 0.0, -60.0]], dtype=torch.float64)  # the joint likelihood's best: candidate 1
    previous = torch.ones(1, 3, dtype=torch.float64)
    joint_mean, _ = adapted_moments(z, log_r, ll, fit, previous, cfg)
    torch.testing.assert_close(joint_mean, z[:, 1], atol=1e-6, rtol=0)
    mean, std = adapted_moments(z, log_r, ll, fit, previous, cfg, parts, [[0], [1]])
    torch.testing.assert_close(mean, torch.tensor([[0.0, 1.0, 6.0]], dtype=torch.float64), atol=1e-6, rtol=0)
    torch.testing.assert_close(std, torch.full((1, 3), 1e-3, dtype=torch.float64), atol=1e-6, rtol=0)
    # a block whose part splits its weight between two candidates takes their weighted mean and spread
    soft = parts.clone()
    soft[0, :, 0] = torch.tensor([0.0, -0.5, -50.0], dtype=torch.float64)
    mean, std = adapted_moments(z, log_r, ll, fit, previous, cfg, soft, [[0], [1]])
    w1 = 1 / (1 + math.exp(0.5))  # candidate 1's share of block 0's weight
    torch.testing.assert_close(mean[0, 0], torch.tensor(w1, dtype=torch.float64), atol=2e-3, rtol=0)
    torch.testing.assert_close(std[0, 0], torch.tensor(math.sqrt(w1 * (1 - w1)), dtype=torch.float64), atol=2e-3, rtol=0)
    torch.testing.assert_close(mean[0, 1:], torch.tensor([1.0, 6.0], dtype=torch.float64), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="block_log_lik of shape"):
        adapted_moments(z, log_r, ll, fit, previous, cfg, parts[..., :1], [[0], [1]])


def test_likelihood_parts_of_blocks_add_up_to_the_gaussian_likelihood(highway_vae, highway_data, batch):
    """``log_likelihood(feature_blocks=...)``: blocks that cover every feature add up to the plain
    Gaussian log-likelihood (no outlier component), and the total is the one without blocks."""
    from bayes_inverse.inference.refinement import log_likelihood

    windows, before, known = batch(highway_data, np.arange(6))
    theta = highway_vae.decode(torch.randn(6, 4, 1, generator=torch.Generator().manual_seed(0))).double()
    plain = log_likelihood(highway_vae, theta, windows, before, known)
    total, parts = log_likelihood(highway_vae, theta, windows, before, known, feature_blocks=[[0], [1]])
    assert parts.shape == (6, 4, 2)
    torch.testing.assert_close(total, plain)
    torch.testing.assert_close(parts.sum(-1), plain)


def test_a_fit_adapts_by_player_blocks(eb_vae, highway_data, same_modes):
    """``adapt_blocks = "players"`` on the highway (one human, its speed from its own features):
    a staged fit runs, records the setting and lands on the speeds of the joint adaptation; an
    unknown setting is refused."""
    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=16, candidates=24, rounds=1, iterations=20, adapt_stages=3)
    start = (eb_vae.prior_log_weights.clone(), eb_vae.prior_means.clone(), eb_vae.prior_stds.clone())
    joint = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0))
    eb_vae.set_latent_prior(*start)
    players = fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, adapt_blocks="players"), torch.Generator().manual_seed(0))
    assert players["config"]["adapt_blocks"] == "players" and joint["config"]["adapt_blocks"] == "joint"
    same_modes(eb_vae, players, joint, cfg.windows)
    assert players["rounds"][0]["median_effective_sample_size"] > 0.5 * joint["rounds"][0]["median_effective_sample_size"]
    with pytest.raises(ValueError, match="adapt_blocks must be one of"):
        EmpiricalPriorConfig(adapt_blocks="humans")


def test_an_episodes_proposal_from_its_windows(eb_vae, highway_data, monkeypatch):
    """With a proposal model and episodes of 3 windows, the first stage's per-episode Gaussian is
    its narrowest window's or the product of its windows' (never wider than the narrowest one in
    any coordinate), from the same amortized posteriors."""
    import bayes_inverse.inference.empirical_bayes.empirical_prior as ep
    from bayes_inverse.inference import load_pretrained

    seen = {}
    real = ep.staged_candidates

    def recording(n, sizes, h, cfg, generator, fit, moments, *args, **kwargs):
        seen[cfg.episode_proposal] = moments
        return real(n, sizes, h, cfg, generator, fit, moments, *args, **kwargs)

    monkeypatch.setattr(ep, "staged_candidates", recording)
    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=4, candidates=8, rounds=1, iterations=5, episode_windows=3, adapt_stages=2)
    start = (eb_vae.prior_log_weights.clone(), eb_vae.prior_means.clone(), eb_vae.prior_stds.clone())
    proposal = load_pretrained("highway")
    for how in ("narrowest", "product"):
        eb_vae.set_latent_prior(*start)
        record = fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, episode_proposal=how), torch.Generator().manual_seed(0),
                                     proposal=proposal)
        assert record["config"]["episode_proposal"] == how and record["rounds"][0]["episodes"] == 4
    (m_n, s_n), (m_p, s_p) = seen["narrowest"], seen["product"]
    assert m_n.shape == m_p.shape == (4, 1)
    assert (s_p <= s_n + 1e-12).all() and (s_p < s_n).any()
