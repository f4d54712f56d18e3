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


def test_round_trip_and_config_check(tmp_path, highway):
    data, summary = generate_dataset(highway, episodes=2, seed=1, progress=False)
    path = data.save(tmp_path / "h.npz")
    back = WindowDataset.load(path, highway)
    for name in ("windows", "before", "theta", "modes", "episode", "start"):
        np.testing.assert_array_equal(getattr(back, name), getattr(data, name))
    assert back.config == highway.config() and back.feature_names == ("robot.v", "human.v")
    with pytest.raises(ValueError, match="different configuration"):
        WindowDataset.load(path, make_scenario("intersection"))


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
