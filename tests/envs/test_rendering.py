import numpy as np
import pytest
from bayes_inverse.envs import BatchedSimulation, make_scenario
from bayes_inverse.envs.rendering import EpisodeRenderer, render_episode, save_animation
from bayes_inverse.envs.scenarios import SCENARIOS


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_frames_with_overlays(name):
    sc = make_scenario(name)
    sim = BatchedSimulation(sc, 1)
    sim.reset(np.random.default_rng(0))
    for _ in range(3):
        sim.step({0: np.zeros((1, sc.game.dynamics.subsystems[0].control_dim))})
    states, theta = sim.states[0, :4].numpy(), sim.theta[0].numpy()
    r = EpisodeRenderer(sc, size_px=200)
    plain = r.draw(states, theta)
    belief = np.random.default_rng(0).normal(sc.hidden(theta), 0.05, (50, sc.hidden_dim))
    over = r.draw(states, theta, {"belief": belief, "predictions": [states[:, :2]], "prediction_weights": [0.5]})
    assert plain.shape == (200, 200, 3) and plain.dtype == np.uint8
    assert (plain != over).any()  # the overlays are drawn


def test_gif_export(tmp_path):
    sc = make_scenario("intersection")
    sim = BatchedSimulation(sc, 1, external=())
    sim.reset(np.random.default_rng(1))
    for _ in range(4):
        sim.step({})
    frames = render_episode(sc, sim.states[0, :5].numpy(), sim.theta[0].numpy(), size_px=120)
    path = save_animation(frames, str(tmp_path / "ep.gif"), fps=5)
    from PIL import Image

    with Image.open(path) as im:
        assert im.n_frames == 5
    with pytest.raises(ValueError, match="unsupported animation format"):
        save_animation(frames, str(tmp_path / "ep.avi"))


@pytest.mark.parametrize("name", ["intersection", "intersection4"])
def test_intersection_frames_label_each_vehicle_and_the_true_goals(name):
    """Like the highway and merge frames, the intersections' label each vehicle with its player
    and speed, and say the episode's true mode."""
    from matplotlib.figure import Figure

    sc = make_scenario(name)
    sim = BatchedSimulation(sc, 1)
    sim.reset(np.random.default_rng(3))
    sim.step({0: np.zeros((1, 2))})
    ax = Figure().add_subplot()
    sc.draw(ax, sim.states[0, :2].numpy(), sim.theta[0].numpy(), {})
    texts = [t.get_text() for t in ax.texts]
    for i, who in enumerate(sc.player_names):
        assert any(t.startswith(f"{who} {sim.states[0, 1, sc.state_slice(i)][2].item():+.2f}") for t in texts), (who, texts)
    assert any(sc.mode_names[int(sim.modes[0])] in t for t in texts)
