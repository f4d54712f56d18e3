import numpy as np
import pytest
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import WindowDataset, generate_dataset, generate_episodes, main, slice_windows


@pytest.fixture(scope="module")
def highway():
    return make_scenario("highway")


def test_windows_are_slices_of_the_episodes(highway):
    states, theta, modes, fb = generate_episodes(highway, 3, seed=0, progress=False)
    data = slice_windows(highway, states, theta, modes, train_episodes=2)
    W, S = highway.window, highway.episode_steps
    assert len(data) == 3 * (S + 1 - W)
    k = 7 + (S + 1 - W)  # episode 1, window 7
    assert data.episode[k] == 1 and data.start[k] == 7
    np.testing.assert_array_equal(data.windows[k], highway.observe(states[1, 8 : 8 + W]))
    np.testing.assert_array_equal(data.before[k], states[1, 7])
    np.testing.assert_array_equal(data.theta[k], theta[1])
    train, val = data.split()
    assert set(train.episode) == {0, 1} and set(val.episode) == {2}


def test_episodes_with_given_hidden_parameters(highway):
    """``hidden``: the episodes play those hidden parameters; the known entries are the default
    draw's (the same stream), the modes are ``mode_of`` them; a wrong shape is refused."""
    _, theta0, _, _ = generate_episodes(highway, 3, seed=2, progress=False)
    h = np.asarray(highway.hidden(theta0))[::-1].copy()  # the same values, other episodes
    states, theta, modes, _ = generate_episodes(highway, 3, seed=2, progress=False, hidden=h)
    idx = list(highway.hidden_indices)
    np.testing.assert_array_equal(theta[:, idx], h)
    known = [i for i in range(theta.shape[1]) if i not in idx]
    np.testing.assert_array_equal(theta[:, known], theta0[:, known])
    np.testing.assert_array_equal(modes, highway.mode_of(theta))
    assert np.isfinite(states).all()
    with pytest.raises(ValueError, match="hidden"):
        generate_episodes(highway, 3, seed=2, progress=False, hidden=h[:2])


def test_round_trip_and_config_check(tmp_path, highway):
    data, summary = generate_dataset(highway, episodes=2, seed=1, progress=False)
    path = data.save(tmp_path / "h.npz")
    back = WindowDataset.load(path, highway)
    for name in ("windows", "before", "theta", "modes", "episode", "start"):
        np.testing.assert_array_equal(getattr(back, name), getattr(data, name))
    assert back.config == highway.config() and back.feature_names == ("robot.v", "human.v")
    with pytest.raises(ValueError, match="different configuration"):
        WindowDataset.load(path, make_scenario("intersection"))
    # extra arrays ride along, the dataset loads as before, and they may not replace its own fields
    more = data.save(tmp_path / "x.npz", extra={"z": np.arange(3.0)})
    np.testing.assert_array_equal(WindowDataset.load(more, highway).windows, data.windows)
    with np.load(more) as f:
        np.testing.assert_array_equal(f["z"], np.arange(3.0))
    with pytest.raises(ValueError, match="windows"):
        data.save(tmp_path / "y.npz", extra={"windows": np.zeros(1)})


def test_generation_is_deterministic_by_seed(highway):
    a, _ = generate_dataset(highway, episodes=2, seed=3, progress=False)
    b, _ = generate_dataset(highway, episodes=2, seed=3, progress=False)
    c, _ = generate_dataset(highway, episodes=2, seed=4, progress=False)
    np.testing.assert_array_equal(a.windows, b.windows)
    assert np.abs(a.windows - c.windows).max() > 0.1


def test_cli(tmp_path, capsys):
    main(["--scenario", "highway", "--episodes", "2", "--out", str(tmp_path / "d.npz"), "--quiet"])
    assert '"windows": 52' in capsys.readouterr().out
    assert len(WindowDataset.load(tmp_path / "d.npz")) == 52


# -- CLI numbers and paths ---------------------------------------------------------------------
@pytest.mark.parametrize("args", [
    ["--episodes", "0"], ["--episodes", "-3"], ["--episodes", "2.5"], ["--batch-size", "0"], ["--seed", "-1"],
    ["--train-episodes", "-1"], ["--episodes", "2", "--train-episodes", "3"], ["--scenario", "nowhere"],
])
def test_cli_refuses_bad_numbers(tmp_path, capsys, args):
    with pytest.raises(SystemExit) as e:
        main(["--scenario", "highway", *args, "--out", str(tmp_path / "d.npz"), "--quiet"])
    assert e.value.code == 2
    assert "argument --" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())  # nothing generated, nothing written


def test_cli_reports_the_path_written(tmp_path, capsys):
    import json

    main(["--scenario", "highway", "--episodes", "1", "--out", str(tmp_path / "sub" / "x"), "--quiet"])
    summary = json.loads(capsys.readouterr().out)
    assert summary["path"] == str(tmp_path / "sub" / "x.npz")
    assert (tmp_path / "sub" / "x.npz").is_file() and not (tmp_path / "sub" / "x").exists()


def test_generate_dataset_refuses_zero_episodes(highway):
    with pytest.raises(ValueError, match="episodes must be >= 1, got 0"):
        generate_dataset(highway, episodes=0, progress=False)
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        generate_episodes(highway, 2, seed=0, batch_size=0, progress=False)


# -- validation at load ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small(highway):
    data, _ = generate_dataset(highway, episodes=1, seed=0, progress=False)
    return data


def _tampered(tmp_path, data, **fields):
    path = data.save(tmp_path / "ok.npz")
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    for k, v in fields.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    out = tmp_path / "bad.npz"
    np.savez(out, **arrays)
    return out


def test_nan_window_is_refused_at_load(tmp_path, small, highway):
    w = small.windows.copy()
    w[3, 2, 1] = np.nan
    path = _tampered(tmp_path, small, windows=w)
    for scenario in (None, highway):
        with pytest.raises(ValueError, match=r"field 'windows' must be finite, found nan at index \(3, 2, 1\)"):
            WindowDataset.load(path, scenario)


@pytest.mark.parametrize("field, value, match", [
    ("windows", lambda d: d.windows[:, :, :1], r"field 'windows' must have 2 features per step"),
    ("windows", lambda d: d.windows[0], r"field 'windows' must be a 3-D array \(N, W, F\), found shape \(15, 2\)"),
    ("windows", lambda d: d.windows.astype(np.complex128), r"field 'windows' must have a floating-point dtype, found complex128"),
    ("before", lambda d: d.before[:-1], r"field 'before' must have 26 rows"),
    ("theta", lambda d: np.where(np.arange(2) == 0, np.inf, d.theta), r"field 'theta' must be finite, found inf"),
    ("modes", lambda d: d.modes.astype(np.float64), r"field 'modes' must have an integer dtype, found float64"),
    ("episode", lambda d: d.episode - 1, r"field 'episode' must be >= 0, found -1"),
    ("train_episodes", lambda d: np.array([1, 2]), r"field 'train_episodes' must be an integer scalar"),
    ("feature_names", lambda d: np.array("[1, 2]"), r"field 'feature_names' must be a JSON list of strings"),
    ("config", lambda d: np.array("{not json"), r"field 'config' must be valid JSON"),
    ("start", None, r"missing field\(s\) \['start'\]"),
])
def test_malformed_fields_are_refused_at_load_naming_the_field(tmp_path, small, field, value, match):
    path = _tampered(tmp_path, small, **{field: None if value is None else value(small)})
    with pytest.raises(ValueError, match=match):
        WindowDataset.load(path)


def test_load_checks_shapes_against_the_scenario(tmp_path, highway, small):
    w = np.concatenate([small.windows, small.windows[:, :1]], 1)  # windows of 16 steps
    path = _tampered(tmp_path, small, windows=w)
    WindowDataset.load(path)  # self-consistent without a scenario
    with pytest.raises(ValueError, match=r"field 'windows' must have shape \(26, 15, 2\) for scenario 'highway', found \(26, 16, 2\)"):
        WindowDataset.load(path, highway)
    path = _tampered(tmp_path, small, modes=small.modes + 2)
    with pytest.raises(ValueError, match=r"field 'modes' must hold labels in 0\.\.1"):
        WindowDataset.load(path, highway)
