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
    mle = MLEstimator(sc, MLEConfig(lr=2.1e-2, steps=10))
    est = sc.hidden(truth) + torch.tensor([[-0.1, 0.08], [0.08, 0.1]])
    known = sc.with_hidden(truth, torch.zeros(2, 2))
    sol = None
    for _ in range(15):  # 15 calls of the reference's 10 steps
        est, loss, sol = mle.update(est, window, before, known, warm_start=sol)
    assert ((est - sc.hidden(truth)).norm(dim=-1) < 0.02).all(), est


def test_mle_stays_in_the_box_and_clips_gradients():
    sc = make_scenario("highway")
    mle = MLEstimator(sc, MLEConfig(lr=100.0, steps=2))
    before = torch.tensor([[30.0, 5.0, 0.0, 12.0]])
    truth = torch.tensor([[5.0, 12.0]])
    with torch.no_grad():
        window, _ = predict_window(sc, sc.hidden(truth), before, truth)
    est, _, _ = mle.update(torch.tensor([[19.9]]), window, before, truth)
    assert 0.0 <= est.item() <= 20.0
    g = torch.Generator().manual_seed(0)
    guesses = mle.uniform_guess(1000, g)
    assert guesses.min() >= 0 and guesses.max() <= 20 and abs(guesses.mean() - 10) < 0.6
