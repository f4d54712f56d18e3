"""The Gauss-Newton (Levenberg-Marquardt) MLE: the exact minimizer where it is known, a misfit
no worse than the gradient MLE's on the same windows, the box, batch independence, settings."""
import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.inference.mle import MLEConfig, MLEstimator

GN = MLEConfig(method="gauss-newton")


@pytest.mark.parametrize("name", ["intersection", "highway"])
def test_a_noise_free_window_gives_back_the_true_parameters(name, prediction_windows):
    sc = make_scenario(name)
    windows, x0, theta = prediction_windows(sc, 6, seed=3)
    truth = sc.hidden(theta)
    span = torch.as_tensor(sc.hidden_high - sc.hidden_low, dtype=torch.float64)
    start = MLEstimator(sc).clamp(truth + 0.03 * span * torch.tensor([1.0, -1.0][:truth.shape[1]]))
    mle = MLEstimator(sc, GN)
    est, loss, sol = mle.update(start, windows, x0, theta, steps=8)
    assert sol.converged.all() and loss.max() < 1e-9  # a global minimizer: the misfit vanishes
    torch.testing.assert_close(est, truth, atol=5e-4 * float(span.max()), rtol=0)  # and it is the truth
    # at the truth the misfit is the inner solves' tolerance and the estimate stays
    est0, loss0, _ = mle.update(truth, windows, x0, theta)
    assert loss0.max() < 1e-9
    torch.testing.assert_close(est0, truth, atol=5e-4 * float(span.max()), rtol=0)


def test_the_misfit_is_no_worse_than_the_gradient_mles_on_the_same_windows(prediction_windows):
    sc = make_scenario("intersection")
    windows, x0, theta = prediction_windows(sc, 12, seed=0)
    grad = MLEstimator(sc, MLEConfig(method="gradient"))
    guess = grad.uniform_guess(12, torch.Generator().manual_seed(1))
    _, loss_grad, _ = grad.update(guess, windows, x0, theta)
    est, loss_gn, _ = MLEstimator(sc, GN).update(guess, windows, x0, theta)
    # per window no worse (to 0.1 %: where both stop in the same local minimum, the gradient
    # steps may crawl a little further), and far lower where the window is in the estimate's basin
    assert (loss_gn <= loss_grad * (1 + 1e-3) + 1e-12).all(), (loss_gn, loss_grad)
    assert loss_gn.median() < 1e-3 * loss_grad.median()
    assert (est >= torch.as_tensor(sc.hidden_low)).all() and (est <= torch.as_tensor(sc.hidden_high)).all()


def test_an_instance_gets_the_same_estimate_alone_and_batched(prediction_windows):
    sc = make_scenario("intersection")
    windows, x0, theta = prediction_windows(sc, 5, seed=7)
    mle = MLEstimator(sc, GN)
    guess = mle.uniform_guess(5, torch.Generator().manual_seed(2))
    est, loss, _ = mle.update(guess, windows, x0, theta)
    i = 3
    one, loss1, _ = mle.update(guess[i:i + 1], windows[i:i + 1], x0[i:i + 1], theta[i:i + 1])
    torch.testing.assert_close(one[0], est[i], atol=1e-9, rtol=0)


def test_the_jacobian_of_the_residual_matches_finite_differences(prediction_windows):
    sc = make_scenario("intersection")
    windows, x0, theta = prediction_windows(sc, 3, seed=4)
    mle = MLEstimator(sc, GN, solver_options=MLEstimator(sc).solver_options.replace(tol=1e-11, max_iter=60, retry=True))
    est = sc.hidden(theta) + 0.02
    r, J, sol = mle.residual_jacobian(est, windows, x0, theta)
    h = 1e-6
    for j in range(est.shape[1]):
        e = torch.zeros_like(est)
        e[:, j] = h
        rp, _, _ = mle.residual_jacobian(est + e, windows, x0, theta, warm_start=sol, jacobian=False)
        rm, _, _ = mle.residual_jacobian(est - e, windows, x0, theta, warm_start=sol, jacobian=False)
        torch.testing.assert_close(J[..., j], (rp - rm) / (2 * h), atol=1e-6, rtol=1e-5)


def test_settings_are_checked():
    with pytest.raises(ValueError, match="method"):
        MLEConfig(method="newton")
    with pytest.raises(ValueError, match="default variant"):
        MLEConfig(method="gauss-newton", stop_below=1e-3)
    with pytest.raises(ValueError, match="gn_steps"):
        MLEConfig(method="gauss-newton", gn_steps=0)
