"""Kept candidates of the empirical-Bayes fit (``inference/prior_candidates.py``): a round's fit
again from its file, refits, shards and merged rounds."""
import dataclasses
import math

import numpy as np
import pytest
import torch
from bayes_inverse.inference.empirical_bayes.empirical_prior import (
    EmpiricalPriorConfig,
    fit_empirical_prior,
)


def test_saved_candidates_give_the_rounds_fit_again(eb_vae, highway_data, tmp_path, eb_prior):
    """``candidates_out``: each round's candidates, log densities, units and EM start are kept;
    EM on them gives that round's fit again (no solve), and a file missing fields is refused."""
    import bayes_inverse.inference.empirical_bayes.empirical_prior as ep

    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=4, candidates=5, rounds=2, iterations=3, episode_windows=2)
    record = fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0), init=eb_prior, candidates_out=tmp_path)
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


def test_refit_from_candidates_sets_the_prior_of_fewer_iterations(eb_vae, highway_data, tmp_path, eb_prior):
    """``--from-candidates``: EM on a kept round (no solve) with a chosen number of iterations
    sets that fit as the model's prior; a model of another latent size is refused."""
    import bayes_inverse.inference.empirical_bayes.empirical_prior as ep

    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=4, candidates=5, rounds=1, iterations=4)
    fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(0), init=eb_prior, candidates_out=tmp_path)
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


def test_refit_pools_shards_of_a_round_and_drops_repeated_units(eb_vae, highway_data, tmp_path, eb_prior):
    """Two shards of one round (same start, separate runs): the refit pools their units, a unit
    both hold counted once; shards from different starts pool from the first one's."""
    import bayes_inverse.inference.empirical_bayes.empirical_prior as ep

    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=4, candidates=5, rounds=1, iterations=2)
    for seed in (0, 1):
        fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(seed), init=eb_prior, candidates_out=tmp_path / f"s{seed}")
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
    other = (eb_prior[0], eb_prior[1] + 0.1, eb_prior[2])
    fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(2), init=other, candidates_out=tmp_path / "s2")
    c = ep.load_candidates(tmp_path / "s2" / "round0.npz")
    keep_c = torch.as_tensor([tuple(r) not in rows_a for r in c["rows"].tolist()])
    mixed = ep.refit_from_candidates(eb_vae, [tmp_path / "s0" / "round0.npz", tmp_path / "s2" / "round0.npz"], 2)
    assert mixed["files_with_another_start"] == 1 and record["files_with_another_start"] == 0
    expected, _ = ep.em_fit(torch.cat([a["z"], c["z"][keep_c]]), torch.cat([a["log_r"], c["log_r"][keep_c]]),
                            torch.cat([a["log_lik"], c["log_lik"][keep_c]]),
                            (a["start_log_weights"], a["start_means"], a["start_stds"]), 2, 1e-3)
    torch.testing.assert_close(eb_vae.prior_means.double(), expected[1], check_dtype=False)


def test_shards_split_the_units_without_overlap(eb_vae, highway_data, tmp_path, eb_prior):
    """``shard = (i, n)``: with one seed, the parts take disjoint units that together are the
    units a single process would take in as many rounds, and draw different candidates."""
    import bayes_inverse.inference.empirical_bayes.empirical_prior as ep

    train, _ = highway_data.split()
    n_units = len(train)
    cfg = EmpiricalPriorConfig(windows=3, candidates=4, rounds=1, iterations=1)
    rows = []
    for i in range(2):
        part = dataclasses.replace(cfg, shard=(i, 2))
        fit_empirical_prior(eb_vae, train, part, torch.Generator().manual_seed(7), init=eb_prior, candidates_out=tmp_path / f"p{i}")
        rows.append(ep.load_candidates(tmp_path / f"p{i}" / "round0.npz"))
    a, b = ({int(r) for r in c["rows"][:, 0]} for c in rows)
    assert len(a) == len(b) == 3 and not a & b
    fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, windows=n_units), torch.Generator().manual_seed(7), init=eb_prior,
                        candidates_out=tmp_path / "one")
    whole = ep.load_candidates(tmp_path / "one" / "round0.npz")
    order = torch.randperm(n_units, generator=torch.Generator().manual_seed(7)).numpy()
    assert a == set(order[0::2][:3].tolist()) and b == set(order[1::2][:3].tolist())
    assert {int(r) for r in whole["rows"][:, 0]} == set(range(n_units))
    assert not torch.equal(rows[0]["z"], rows[1]["z"])
    for bad in ((2, 2), (-1, 2), (0, 0)):
        with pytest.raises(ValueError, match="shard"):
            EmpiricalPriorConfig(shard=bad)


def test_merging_repeated_units_pools_their_candidates(eb_vae, highway_data, tmp_path, eb_prior):
    """``merge_repeated``: a unit two files hold keeps both files' candidates (each under its own
    proposal density), a unit one file holds is padded with weight-0 candidates; the fit is EM's
    on exactly those candidates."""

    import bayes_inverse.inference.empirical_bayes.empirical_prior as ep

    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=len(train), candidates=4, rounds=1, iterations=1)
    fit_empirical_prior(eb_vae, train, cfg, torch.Generator().manual_seed(1), init=eb_prior, candidates_out=tmp_path / "a")
    fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, windows=3, candidates=2), torch.Generator().manual_seed(2),
                        init=eb_prior, candidates_out=tmp_path / "b")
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


def test_merging_refuses_candidates_scored_on_another_noise_draw(eb_vae, highway_data, tmp_path, eb_prior):
    """Each unit's file keeps a digest of the windows its likelihoods were scored on: rounds
    over the same windows merge (checked), rounds with ``noisy_windows`` (each its own noise
    draw) are refused, and files kept before the digests merge, counted as unchecked."""
    import bayes_inverse.inference.empirical_bayes.empirical_prior as ep

    train, _ = highway_data.split()
    cfg = EmpiricalPriorConfig(windows=3, candidates=3, rounds=1, iterations=1, episode_windows=2)
    for name, seed, noisy in (("a", 1, False), ("b", 2, False), ("na", 1, True), ("nb", 2, True)):
        fit_empirical_prior(eb_vae, train, dataclasses.replace(cfg, noisy_windows=noisy), torch.Generator().manual_seed(seed),
                            init=eb_prior, candidates_out=tmp_path / name)
    a, b, na = (ep.load_candidates(tmp_path / x / "round0.npz") for x in ("a", "b", "na"))
    assert a["window_digests"].shape == (3,) and len(set(a["window_digests"].tolist())) == 3
    where = {tuple(r): int(d) for r, d in zip(a["rows"].tolist(), a["window_digests"])}
    same = [(tuple(r), int(d)) for r, d in zip(b["rows"].tolist(), b["window_digests"]) if tuple(r) in where]
    assert same and all(where[r] == d for r, d in same)  # the same episode's plain windows: the same digest
    assert all(where.get(tuple(r), -1) != int(d) for r, d in zip(na["rows"].tolist(), na["window_digests"]))
    record = ep.refit_from_candidates(eb_vae, [tmp_path / "a" / "round0.npz", tmp_path / "b" / "round0.npz"], 1, merge_repeated=True)
    assert record["repeated_units_merged"] == len(same) and record["repeated_units_merged_unchecked"] == 0
    nb = ep.load_candidates(tmp_path / "nb" / "round0.npz")
    if {tuple(r) for r in na["rows"].tolist()} & {tuple(r) for r in nb["rows"].tolist()}:
        with pytest.raises(ValueError, match="other windows"):
            ep.refit_from_candidates(eb_vae, [tmp_path / "na" / "round0.npz", tmp_path / "nb" / "round0.npz"], 1, merge_repeated=True)
    with pytest.raises(ValueError, match="other windows"):  # the same units, noiseless and noisy
        ep.refit_from_candidates(eb_vae, [tmp_path / "a" / "round0.npz", tmp_path / "na" / "round0.npz"], 1, merge_repeated=True)
    # without merging, a repeated unit is dropped whatever its windows
    assert ep.refit_from_candidates(eb_vae, [tmp_path / "a" / "round0.npz", tmp_path / "na" / "round0.npz"], 1)["episodes"] == 3
    with np.load(tmp_path / "na" / "round0.npz") as f:  # a file kept before the digests
        np.savez(tmp_path / "old.npz", **{k: f[k] for k in f.files if k != "window_digests"})
    assert ep.load_candidates(tmp_path / "old.npz")["window_digests"] is None
    old = ep.refit_from_candidates(eb_vae, [tmp_path / "a" / "round0.npz", tmp_path / "old.npz"], 1, merge_repeated=True)
    assert old["repeated_units_merged"] == old["repeated_units_merged_unchecked"] == 3
    with pytest.raises(ValueError, match="other windows"):  # a digest after an unchecked file is still checked
        ep.refit_from_candidates(eb_vae, [tmp_path / "old.npz", tmp_path / "a" / "round0.npz", tmp_path / "na" / "round0.npz"], 1,
                                 merge_repeated=True)
