"""The sleep phase's simulations kept on disk and pooled from shards (``inference/sleep_simulations.py``)."""
import dataclasses
import json

import numpy as np
import pytest
import torch
from bayes_inverse.inference.checkpoints import load_model, save_model
from bayes_inverse.inference.training.forward_kl import ForwardKLConfig, main, simulate, train_encoder, with_encoder
from bayes_inverse.inference.training.sleep_simulations import (
    FIELDS,
    load_simulations,
    model_fingerprint,
    save_simulations,
)


def test_kept_simulations_load_as_made_and_pool_in_order(highway_data, eb_model, tmp_path):
    model = eb_model()
    a = simulate(model, highway_data, 30, torch.Generator().manual_seed(1))
    b = simulate(model, highway_data, 20, torch.Generator().manual_seed(2))
    save_simulations(tmp_path / "a.npz", a, model, highway_data, seed=1)
    save_simulations(tmp_path / "b.npz", b, model, highway_data)
    one = load_simulations(tmp_path / "a.npz", model, highway_data)
    for k in FIELDS:
        torch.testing.assert_close(one[k], a[k], rtol=0, atol=0)
    both = load_simulations([tmp_path / "a.npz", tmp_path / "b.npz"], model, highway_data)
    for k in FIELDS:
        torch.testing.assert_close(both[k], torch.cat([a[k], b[k]]), rtol=0, atol=0)
    assert one["seeds"] == [1] and both["seeds"] == [1, None]
    assert not list(tmp_path.glob("*.partial"))


def test_training_on_kept_simulations_is_training_on_fresh_ones(highway_data, eb_model, tmp_path):
    cfg = ForwardKLConfig(objective="sleep", simulations=200, epochs=2, batch_size=64)
    fresh = eb_model()
    rec_fresh = train_encoder(fresh, highway_data, cfg, torch.Generator().manual_seed(5))
    kept = eb_model()
    g = torch.Generator().manual_seed(5)
    sims = simulate(kept, highway_data, 200, g)
    save_simulations(tmp_path / "s.npz", sims, kept, highway_data)
    rec_kept = train_encoder(kept, highway_data, cfg, g, simulations=load_simulations(tmp_path / "s.npz", kept, highway_data))
    assert rec_kept["history"] == rec_fresh["history"] and rec_kept["sleep"]["made_before"]
    for (name, p), q in zip(fresh.encoder.named_parameters(), kept.encoder.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=0, msg=name)


def test_files_of_another_model_split_or_seed_are_refused(highway_data, eb_model, tmp_path):
    model = eb_model()
    sims = simulate(model, highway_data, 10, torch.Generator().manual_seed(1))
    save_simulations(tmp_path / "a.npz", sims, model, highway_data, seed=1)
    save_simulations(tmp_path / "again.npz", sims, model, highway_data)
    with pytest.raises(ValueError, match="same simulations"):
        load_simulations([tmp_path / "a.npz", tmp_path / "again.npz"], model, highway_data)
    # one seed, another count: other latents, but the same start rows
    more = simulate(model, highway_data, 12, torch.Generator().manual_seed(1))
    save_simulations(tmp_path / "more.npz", more, model, highway_data, seed=1)
    with pytest.raises(ValueError, match="under seed 1"):
        load_simulations([tmp_path / "a.npz", tmp_path / "more.npz"], model, highway_data)
    other = eb_model()
    with torch.no_grad():
        other.prior_means.add_(0.01)
    assert model_fingerprint(other) != model_fingerprint(model)
    with pytest.raises(ValueError, match="another generative model"):
        load_simulations(tmp_path / "a.npz", other, highway_data)
    # a fresh encoder, of any size and input, is the same generative model
    enc = eb_model()
    torch.nn.init.zeros_(next(enc.encoder.parameters()))
    assert model_fingerprint(enc) == model_fingerprint(model)
    assert model_fingerprint(with_encoder(model, 3, True, highway_data)) == model_fingerprint(model)
    fresh = with_encoder(model, fresh=True)  # the same architecture, a new encoder
    assert fresh is not model and model_fingerprint(fresh) == model_fingerprint(model)
    assert any(not torch.equal(a, b) for a, b in zip(fresh.encoder.parameters(), model.encoder.parameters()))
    assert with_encoder(model) is model
    with torch.no_grad():  # the feature statistics are the generative model's
        other = eb_model()
        other.feature_std.mul_(1.01)
    assert model_fingerprint(other) != model_fingerprint(model)
    train, _ = highway_data.split()
    with pytest.raises(ValueError, match="another training split"):
        load_simulations(tmp_path / "a.npz", model, train)
    np.savez(tmp_path / "bad.npz", z=np.zeros(3))
    np.save(tmp_path / "array.npy", np.zeros(3))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    for name in ("bad.npz", "array.npy", "junk.npz"):
        with pytest.raises(ValueError, match="not a file of sleep simulations"):
            load_simulations(tmp_path / name, model, highway_data)
    with np.load(tmp_path / "a.npz") as f:
        fields = dict(f)
    broken = {"shapes": {"mean": fields["mean"][:, :-1]}, "rows integers": {"rows": fields["rows"].astype(float)},
              "booleans": {"converged": fields["converged"].astype(np.int8)},
              "index the": {"rows": fields["rows"] + len(highway_data)},
              "non-finite": {"mean": np.where(np.arange(10)[:, None, None] == 3, np.nan, fields["mean"])}}
    for match, change in broken.items():
        np.savez(tmp_path / "broken.npz", **{**fields, **change})
        with pytest.raises(ValueError, match=match):
            load_simulations(tmp_path / "broken.npz", model, highway_data)


def test_cli_shards_then_pools(highway_data, eb_model, tmp_path, capsys):
    model = eb_model()
    save_model(model, tmp_path / "prior.pt")
    data = str(highway_data.save(tmp_path / "hw.npz"))
    base = ["--model", str(tmp_path / "prior.pt"), "--dataset", data, "--quiet"]  # the sleep phase by default
    for seed in (1, 2):
        main([*base, "--simulations", "120", "--seed", str(seed), "--save-simulations", str(tmp_path / f"s{seed}.npz"),
              "--simulate-only"])
        made = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert made["made"] == 120 and made["converged"] == 120
    shards = [str(tmp_path / "s1.npz"), str(tmp_path / "s2.npz")]
    main([*base, "--out", str(tmp_path / "sleep"), "--epochs", "2", "--from-simulations", *shards])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    record = json.loads((tmp_path / "sleep" / "record.json").read_text())
    assert record["sleep"]["simulations"] == 240 and record["config"]["simulations"] == 240
    assert len(record["sleep"]["from_simulations"]) == 2 and record["config"]["objective"] == "sleep"
    torch.testing.assert_close(load_model(out["model"]).prior_means, model.prior_means)
    bad = {"--simulate-only": ["--out", "x", "--simulate-only"],
           "wake": ["--out", "x", "--objective", "wake", "--from-simulations", *shards],
           "both ways": ["--out", "x", "--from-simulations", *shards, "--save-simulations", str(tmp_path / "s3.npz")],
           "no --out": ["--from-simulations", *shards],
           "a shard's seed": ["--out", "x", "--seed", "2", "--from-simulations", *shards]}
    for why, extra in bad.items():
        with pytest.raises(SystemExit):
            main([*base, *extra])
        assert "error" in capsys.readouterr().err, why


def test_episode_simulations_are_the_scenarios_play_from_prior_draws(highway_data, eb_model):
    """``simulate_episodes``: every window of every episode, each row's latent the one its
    episode's hidden parameters decode from, the windows the scenario's observations of its
    states, the same for the same streams."""
    from bayes_inverse.inference.training.sleep_simulations import simulate_episodes

    model = eb_model()
    sc = model.scenario
    make = lambda: simulate_episodes(model, 3, 4, torch.Generator().manual_seed(4))  # noqa: E731
    data, sims, summary = make()
    per = sc.episode_steps + 1 - sc.window
    assert len(data) == 3 * per and summary["episodes"] == 3 and summary["windows"] == len(data)
    assert set(np.unique(data.episode)) == {0, 1, 2} and data.train_episodes == 3
    torch.testing.assert_close(model.decode(sims["z"]).double(), torch.as_tensor(sc.hidden(data.theta)), rtol=0, atol=1e-6)
    assert sims["converged"].all() and torch.equal(sims["rows"], torch.arange(len(data)))
    torch.testing.assert_close(sims["mean"], model.normalize(torch.as_tensor(data.windows, dtype=sims["mean"].dtype)))
    # consecutive windows of an episode overlap: the second's first frame is the first's second
    np.testing.assert_array_equal(data.windows[1, 0], data.windows[0, 1])
    again, sims2, _ = make()
    np.testing.assert_array_equal(again.windows, data.windows)
    torch.testing.assert_close(sims2["z"], sims["z"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="episodes"):
        simulate_episodes(model, 0, 0, torch.Generator())


def test_cli_sleep_episodes(highway_data, eb_model, tmp_path, capsys):
    model = eb_model()
    save_model(model, tmp_path / "prior.pt")
    data = str(highway_data.save(tmp_path / "hw.npz"))
    base = ["--model", str(tmp_path / "prior.pt"), "--dataset", data, "--quiet"]
    main([*base, "--out", str(tmp_path / "ep"), "--epochs", "2", "--sleep-episodes", "10", "--keep-best"])
    record = json.loads((tmp_path / "ep" / "record.json").read_text())
    assert record["config"]["keep_best"] and record["best_epoch"] in (1, 2)
    per = model.scenario.episode_steps + 1 - model.scenario.window
    assert record["config"]["objective"] == "sleep" and record["sleep"]["episodes"]["episodes"] == 10
    assert record["sleep"]["simulations"] == 10 * per
    torch.testing.assert_close(load_model(tmp_path / "ep" / "model.pt").prior_means, model.prior_means)
    bad = {"wake": ["--out", "x", "--sleep-episodes", "4", "--objective", "wake"],
           "kept": ["--out", "x", "--sleep-episodes", "4", "--save-simulations", str(tmp_path / "s.npz")],
           "negative": ["--out", "x", "--sleep-episodes", "-1"]}
    for why, extra in bad.items():
        with pytest.raises(SystemExit):
            main([*base, *extra])
        assert "error" in capsys.readouterr().err, why


def test_kept_episode_simulations_pool_with_episodes_renumbered(eb_model, tmp_path):
    """``save_episode_simulations`` / ``load_episode_simulations``: a shard loads as simulated;
    shards pool in order with their episodes renumbered; a repeated seed or another generative
    model is refused."""
    from bayes_inverse.inference.training.sleep_simulations import (
        load_episode_simulations,
        save_episode_simulations,
        simulate_episodes,
    )

    model = eb_model()
    a = simulate_episodes(model, 2, 7, torch.Generator().manual_seed(7))
    b = simulate_episodes(model, 3, 8, torch.Generator().manual_seed(8))
    save_episode_simulations(tmp_path / "a.npz", a[0], a[1], model, 7, a[2])
    save_episode_simulations(tmp_path / "b.npz", b[0], b[1], model, 8, b[2])
    assert not list(tmp_path.glob("*partial*"))
    data, sims, summary = load_episode_simulations([tmp_path / "a.npz", tmp_path / "b.npz"], model)
    np.testing.assert_array_equal(data.windows, np.concatenate([a[0].windows, b[0].windows]))
    np.testing.assert_array_equal(data.episode, np.concatenate([a[0].episode, b[0].episode + 2]))
    assert data.train_episodes == 5 and summary["episodes"] == 5 and summary["seeds"] == [7, 8] and summary["prior"] == "model"
    assert summary["windows"] == len(data) and summary["fallback_steps"] == a[2]["fallback_steps"] + b[2]["fallback_steps"]
    for k in ("z", "mean", "converged"):
        torch.testing.assert_close(sims[k], torch.cat([a[1][k], b[1][k]]), rtol=0, atol=0)
    assert torch.equal(sims["rows"], torch.arange(len(data)))
    save_episode_simulations(tmp_path / "again.npz", b[0], b[1], model, 7)
    with pytest.raises(ValueError, match="under seed 7"):
        load_episode_simulations([tmp_path / "a.npz", tmp_path / "again.npz"], model)
    save_episode_simulations(tmp_path / "true.npz", b[0], b[1], model, 9, {**b[2], "prior": "true"})
    with pytest.raises(ValueError, match="true prior"):
        load_episode_simulations([tmp_path / "a.npz", tmp_path / "true.npz"], model)
    other = eb_model()
    with torch.no_grad():
        other.prior_means.add_(0.01)
    with pytest.raises(ValueError, match="another generative model"):
        load_episode_simulations(tmp_path / "a.npz", other)
    save_simulations(tmp_path / "windows.npz", simulate(model, a[0], 4, torch.Generator()), model, a[0], seed=1)
    with pytest.raises(ValueError, match="not a window dataset"):
        load_episode_simulations(tmp_path / "windows.npz", model)
    with pytest.raises(ValueError, match=r"\.npz"):
        save_episode_simulations(tmp_path / "a.bin", a[0], a[1], model, 7)


def test_keep_best_keeps_the_epoch_of_lowest_validation_loss(highway_data, eb_model):
    """``ForwardKLConfig(keep_best=True)``: the encoder left is the one after the epoch whose
    validation loss was lowest (``best_epoch``), whatever came after it."""
    model = eb_model()
    sims = simulate(model, highway_data, 300, torch.Generator().manual_seed(3))
    states = []
    cfg = ForwardKLConfig(objective="sleep", epochs=6, batch_size=32, lr=3e-2, lr_final=3e-2, keep_best=True)
    rec = train_encoder(model, highway_data, cfg, torch.Generator().manual_seed(4), simulations=sims,
                        on_epoch=lambda row: states.append({k: v.clone() for k, v in model.encoder.state_dict().items()}))
    vals = [row["sleep_val"] for row in rec["history"]]
    assert rec["best_epoch"] == 1 + int(np.argmin(vals)) < len(vals), vals  # lr 3e-2 overshoots: not the last
    for k, v in model.encoder.state_dict().items():
        torch.testing.assert_close(v, states[rec["best_epoch"] - 1][k], rtol=0, atol=0, msg=k)
    last = train_encoder(eb_model(), highway_data, dataclasses.replace(cfg, keep_best=False), torch.Generator().manual_seed(4),
                         simulations=sims)
    assert "best_epoch" not in last and [r["sleep_val"] for r in last["history"]] == vals
