"""A mixture prior factored over players (``inference/prior_factors.py``): EM under the ties
(``prior_em.em_fit`` with ``factors``) is monotone, keeps the ties, equals plain EM for a single
block, and recovers a product prior from few units per joint mode."""
import dataclasses
import itertools
import math
from pathlib import Path

import pytest
import torch
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.empirical_bayes.empirical_prior import (
    EmpiricalPriorConfig,
    fit_empirical_prior,
    prior_factors_of,
)
from bayes_inverse.inference.empirical_bayes.prior_em import em_fit
from bayes_inverse.inference.empirical_bayes.prior_factors import (
    factored_m_step,
    is_tied,
    player_factors,
    product_factors,
    tie_mixture,
)
from bayes_inverse.inference.empirical_bayes.prior_starts import kmeans_start
from bayes_inverse.inference.latent_prior import shared_mixture_log_density

D = torch.float64
#: three players, two modes each, 2-D parameters: the modes' centres per player
CENTRES = torch.tensor([[[-1.0, 0.5], [1.0, -0.5]], [[0.5, 1.0], [-0.5, -1.0]], [[1.2, 0.0], [-1.2, 0.3]]], dtype=D)
BLOCKS = [[0, 1], [2, 3], [4, 5]]


def product_units(n, seed, prior_std=0.1, lik_std=0.05, S=64, spread=0.06):
    """``n`` units from the product prior (each player's mode a fair coin), each with ``S``
    candidates from a Gaussian of ``spread`` about a noisy observation of its truth, and the
    Gaussian log-likelihood of that observation: ``(z, log_r, log_lik, (truth modes, truth))``."""
    g = torch.Generator().manual_seed(seed)
    modes = torch.randint(2, (n, 3), generator=g)
    truth = torch.cat([CENTRES[b][modes[:, b]] for b in range(3)], 1) + prior_std * torch.randn(n, 6, generator=g, dtype=D)
    y = truth + lik_std * torch.randn(n, 6, generator=g, dtype=D)
    z = y[:, None] + spread * torch.randn(n, S, 6, generator=g, dtype=D)
    log_r = (-0.5 * ((z - y[:, None]) / spread) ** 2 - math.log(spread) - 0.5 * math.log(2 * math.pi)).sum(-1)
    log_lik = (-0.5 * ((z - y[:, None]) / lik_std) ** 2).sum(-1)
    return z, log_r, log_lik, (modes, truth)


def mixture_density_close(a, b, points, tol=1e-8):
    torch.testing.assert_close(shared_mixture_log_density(points, *a), shared_mixture_log_density(points, *b), atol=tol, rtol=0)


def test_factors_are_the_modes_combinations_and_bad_shapes_are_refused():
    f = player_factors(BLOCKS, 8, 6)
    assert f.per_block == 2 and f.codes.shape == (8, 3) and len({tuple(c) for c in f.codes.tolist()}) == 8
    with pytest.raises(ValueError, match="no such power"):
        player_factors(BLOCKS, 6, 6)
    with pytest.raises(ValueError, match="partition"):
        product_factors([[0, 1], [1, 2]], 2, 3)
    with pytest.raises(ValueError, match="factors of 8 joint components"):
        z, log_r, ll, _ = product_units(8, 0)
        em_fit(z, log_r, ll, kmeans_start(z[:, 0], 4, 1e-3, torch.Generator().manual_seed(0)), 5, 1e-3, f)


def test_tied_em_is_monotone_keeps_the_ties_and_a_tied_start_is_a_fixed_point_of_tying():
    f = player_factors(BLOCKS, 8, 6)
    z, log_r, ll, _ = product_units(40, 1)
    start = kmeans_start(z.mean(1), 8, 1e-3, torch.Generator().manual_seed(0))
    assert not is_tied(f, start)
    fit, trace = em_fit(z, log_r, ll, start, 30, 1e-3, f)
    assert is_tied(f, fit)
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(trace)), trace
    points = torch.randn(200, 6, generator=torch.Generator().manual_seed(2), dtype=D)
    mixture_density_close(tie_mixture(f, fit), fit, points)


def test_one_block_is_plain_em():
    """A single block of ``K`` modes: the ties are none, and EM under them is plain EM (the same
    mixture, up to the order of its components)."""
    z, log_r, ll, _ = product_units(30, 3)
    z, log_r, ll = z[..., :2], (log_r * 0), ll * 0 + (-0.5 * ((z[..., :2] - z[..., :2].mean(1, keepdim=True)) / 0.05) ** 2).sum(-1)
    start = kmeans_start(z.mean(1), 3, 1e-3, torch.Generator().manual_seed(0))
    plain, trace_p = em_fit(z, log_r, ll, start, 20, 1e-3)
    tied, trace_t = em_fit(z, log_r, ll, start, 20, 1e-3, product_factors([[0, 1]], 3, 2))
    mixture_density_close(plain, tied, torch.randn(100, 2, generator=torch.Generator().manual_seed(4), dtype=D), tol=1e-6)
    torch.testing.assert_close(torch.tensor(trace_p), torch.tensor(trace_t), atol=1e-9, rtol=0)


def test_tied_em_recovers_each_players_modes_where_joint_components_have_few_units():
    """24 units over 8 joint modes (1 to 5 each): each player's modes are learned from about 12
    units under the ties, their centres within 0.04 of those units' truths and their stds near
    the true 0.1; the joint mixture, whose components each see only their combination's units,
    places its centres no better (on this draw it also collapses one onto a point)."""
    f = player_factors(BLOCKS, 8, 6)
    z, log_r, ll, (modes, truth) = product_units(24, 5)
    start = kmeans_start(z.mean(1), 8, 1e-3, torch.Generator().manual_seed(1))
    tied, _ = em_fit(z, log_r, ll, start, 100, 1e-3, f)
    joint, _ = em_fit(z, log_r, ll, start, 100, 1e-3)

    def per_player_error(fit):  # each player's two modes: the weighted centres of the components nearest each true
        # centre, against the mean of the units' truths in that mode (what the data can say)
        w, m = fit[0].exp(), fit[1]
        errs = []
        for b, idx in enumerate(BLOCKS):
            for c in range(2):
                near = (m[:, idx] - CENTRES[b, c]).norm(dim=-1) < (m[:, idx] - CENTRES[b, 1 - c]).norm(dim=-1)
                if not near.any():
                    errs.append(math.inf)
                    continue
                centre = (w[near, None] * m[near][:, idx]).sum(0) / w[near].sum()
                errs.append(float((centre - truth[modes[:, b] == c][:, idx].mean(0)).abs().max()))
        return max(errs)

    e_tied, e_joint = per_player_error(tied), per_player_error(joint)
    assert e_tied < 0.04 and e_tied <= e_joint, (e_tied, e_joint)
    assert (tied[2] > 0.05).all() and (tied[2] < 0.2).all(), tied[2]  # the true 0.1: none collapsed or straddling


def test_a_fit_factored_over_one_player_is_the_joint_fit(eb_vae, highway_data, eb_prior):
    """The highway has one human: ``prior_factors = "players"`` is one block of ``K`` modes, and
    the fit lands on the joint fit's prior (up to the order of its components); a model whose
    components are no power of the players' count is refused."""
    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=8, candidates=12, rounds=2, iterations=20, episode_windows=3)
    joint = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0))["prior"]
    eb_vae.set_latent_prior(*eb_prior)
    tied = fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, prior_factors="players"),
                               torch.Generator().manual_seed(0))["prior"]
    as_fit = lambda p: (torch.tensor(p["weights"], dtype=D).log(), torch.tensor(p["means"], dtype=D), torch.tensor(p["stds"], dtype=D))  # noqa: E731
    mixture_density_close(as_fit(joint), as_fit(tied), torch.linspace(-3, 3, 61, dtype=D)[:, None], tol=1e-6)
    assert prior_factors_of(eb_vae, "joint") is None
    with pytest.raises(ValueError, match="prior_factors must be one of"):
        EmpiricalPriorConfig(prior_factors="humans")
    four = load_model(Path(__file__).resolve().parents[3] / "inference/checkpoints/intersection4_eb_closed_loop.pt")
    f = prior_factors_of(four, "players")
    assert f.blocks == ((0, 1), (2, 3), (4, 5)) and f.per_block == 2


def test_the_pooled_m_step_is_the_closed_form_on_interleaved_blocks():
    """Blocks that interleave coordinates (``[[0, 3], [1, 4], [2, 5]]``): each block's mode weight,
    mean and variance are the responsibility sums over the joint components with that mode,
    computed directly; the joint weights are their products."""
    blocks = [[0, 3], [1, 4], [2, 5]]
    f = product_factors(blocks, 2, 6)
    g = torch.Generator().manual_seed(7)
    cand = torch.randn(5, 9, 6, generator=g, dtype=D)
    resp = torch.softmax(torch.randn(5, 9 * 8, generator=g, dtype=D), -1).view(5, 9, 8)
    lw, mean, std = factored_m_step(f, resp, cand, 1e-6)
    for b, idx in enumerate(blocks):
        for c in range(2):
            r = resp[..., f.codes[:, b] == c].sum(-1)  # (N, S)
            w = r.sum() / resp.sum()
            m = (r[..., None] * cand[..., idx]).sum((0, 1)) / r.sum()
            v = (r[..., None] * (cand[..., idx] - m) ** 2).sum((0, 1)) / r.sum()
            k = f.codes[:, b] == c
            torch.testing.assert_close(lw.exp()[k].sum(), w)
            torch.testing.assert_close(mean[k][:, idx], m.expand(int(k.sum()), 2))
            torch.testing.assert_close(std[k][:, idx], v.sqrt().expand(int(k.sum()), 2))
    assert is_tied(f, (lw, mean, std))


def test_a_start_with_fewer_distinct_modes_than_asked_stays_finite():
    """A joint start whose components share one mean in a block (e.g. two modes collapsed onto
    the same point) still ties into ``C`` modes per block, all finite, and EM runs from it."""
    f = player_factors(BLOCKS, 8, 6)
    z, log_r, ll, _ = product_units(16, 6)
    start = (torch.full((8,), -math.log(8), dtype=D), torch.zeros(8, 6, dtype=D), torch.ones(8, 6, dtype=D))
    tied = tie_mixture(f, start)
    assert all(torch.isfinite(t).all() for t in tied) and is_tied(f, tied)
    fit, trace = em_fit(z, log_r, ll, start, 10, 1e-3, f)
    assert all(torch.isfinite(t).all() for t in fit) and math.isfinite(trace[-1])
