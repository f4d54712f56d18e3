import math

import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.inference.mle import MLEConfig, MLEstimator
from bayes_inverse.inference.observation_model import predict_window


def test_mle_recovers_the_goal_from_an_informative_window():
    sc = make_scenario("intersection")
    # humans close to their goals: the observed window shows where they stop
    before = torch.tensor([
        [0.15, -0.9, 0.0, math.pi / 2, 0.25, -0.15, 0.1, 0.0],
        [0.15, -0.9, 0.0, math.pi / 2, -0.15, -0.25, 0.1, -math.pi / 2],
    ])
    truth = torch.tensor([[0.15, 0.5, 0.45, -0.15], [0.15, 0.5, -0.15, -0.45]])
    with torch.no_grad():
        window, _ = predict_window(sc, sc.hidden(truth), before, truth)
    mle = MLEstimator(sc, MLEConfig(method="gradient", lr=2.1e-2, steps=10))
    est = sc.hidden(truth) + torch.tensor([[-0.1, 0.08], [0.08, 0.1]])
    known = sc.with_hidden(truth, torch.zeros(2, 2))
    sol = None
    for _ in range(15):  # 15 calls of the reference's 10 steps
        est, loss, sol = mle.update(est, window, before, known, warm_start=sol)
    assert ((est - sc.hidden(truth)).norm(dim=-1) < 0.02).all(), est


def test_mle_stays_in_the_box_and_clips_gradients():
    sc = make_scenario("highway")
    mle = MLEstimator(sc, MLEConfig(method="gradient", lr=100.0, steps=2))
    before = torch.tensor([[30.0, 5.0, 0.0, 12.0]])
    truth = torch.tensor([[5.0, 12.0]])
    with torch.no_grad():
        window, _ = predict_window(sc, sc.hidden(truth), before, truth)
    est, _, _ = mle.update(torch.tensor([[19.9]]), window, before, truth)
    assert 0.0 <= est.item() <= 20.0
    g = torch.Generator().manual_seed(0)
    guesses = mle.uniform_guess(1000, g)
    assert guesses.min() >= 0 and guesses.max() <= 20 and abs(guesses.mean() - 10) < 0.6


def test_stopped_instances_leave_the_batch_and_every_instance_gets_its_estimate_alone(monkeypatch):
    """Early stopping (the original profile's MLE): an instance that stops keeps its estimate and
    the later steps solve the games of the others only; each estimate is the one it gets alone."""
    import bayes_inverse.inference.mle as mle_module

    sc = make_scenario("intersection")
    before = torch.tensor([[0.15, -0.9, 0.0, math.pi / 2, 0.25, -0.15, 0.1, 0.0]]).repeat(4, 1)
    truth = torch.tensor([[0.15, 0.5, 0.45, -0.15]]).repeat(4, 1)
    with torch.no_grad():
        window, _ = predict_window(sc, sc.hidden(truth), before, truth)
    known = sc.with_hidden(truth, torch.zeros(4, 2))
    est0 = sc.hidden(truth) + torch.tensor([[0.0, 0.0], [0.1, -0.08], [0.0, 0.0], [-0.05, 0.1]])  # rows 0, 2: exact
    mle = MLEstimator(sc, MLEConfig(method="gradient", steps=6, stop_below=1e-6, clamp="before_step"))
    sizes = []
    real = mle_module.predict_window

    def spy(scenario, theta_hidden, *a, **k):
        sizes.append(theta_hidden.shape[0])
        return real(scenario, theta_hidden, *a, **k)

    monkeypatch.setattr(mle_module, "predict_window", spy)
    est, loss, sol = mle.update(est0, window, before, known)
    # the rows started at the truth stop within a few steps, and then their games are not solved
    assert sizes[0] == 4 and sizes == sorted(sizes, reverse=True) and sizes[-1] <= 2, sizes
    torch.testing.assert_close(est[[0, 2]], est0[[0, 2]].double(), rtol=0, atol=1e-4)
    assert sol.batch_size == 4 and loss.shape == (4,)
    for i in range(4):
        alone, loss_i, sol_i = mle.update(est0[i : i + 1], window[i : i + 1], before[i : i + 1], known[i : i + 1])
        torch.testing.assert_close(est[i : i + 1], alone, rtol=0, atol=1e-8)
        torch.testing.assert_close(loss[i : i + 1], loss_i, rtol=0, atol=1e-10)
        torch.testing.assert_close(sol.states[i : i + 1], sol_i.states, rtol=0, atol=1e-8)
