"""The closed-loop observation model (``observation_model.rollout_window``): the receding-horizon
play the windows come from, re-planned every step."""
import dataclasses

import numpy as np
import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import generate_dataset
from bayes_inverse.inference.observation_model import rollout_window
from bayes_inverse.inference.quality.report import reference_key
from bayes_inverse.inference.refinement import log_likelihood
from bayes_inverse.inference.training.train import feature_statistics
from bayes_inverse.inference.vae import StructuredVAE, VAEConfig
from bayes_inverse.solver import SolverOptions


@pytest.fixture(scope="module")
def intersection():
    return make_scenario("intersection")


@pytest.fixture(scope="module")
def episodes(intersection):
    data, summary = generate_dataset(intersection, episodes=2, train_episodes=2, seed=3, progress=False)
    return data


def _rows(data, n=8):
    return np.round(np.linspace(0, len(data) - 1, n)).astype(np.int64)


def _inputs(sc, data, rows):
    theta = torch.as_tensor(data.theta[rows])
    return (torch.as_tensor(np.asarray(sc.hidden(data.theta[rows]))), torch.as_tensor(data.before[rows]),
            sc.known_parameters(theta))


def test_rollout_at_the_truth_reproduces_the_episodes_windows(intersection, episodes):
    sc, rows = intersection, _rows(episodes)
    hidden, before, known = _inputs(sc, episodes, rows)
    pred, info = rollout_window(sc, hidden, before, known)
    assert pred.shape == episodes.windows[rows].shape
    assert info.step_iterations.shape == (len(rows), sc.window) and (info.step_iterations >= 1).all()
    torch.testing.assert_close(info.iterations, info.step_iterations.sum(-1), rtol=0, atol=0)
    ok = (info.fallback_steps == 0).numpy()
    assert ok.sum() >= len(rows) - 1
    err = np.abs(pred.numpy() - episodes.windows[rows])[ok]
    # only the first re-plan starts cold (the episode's was warm-started): the solver's tolerance
    assert err.max() < 1e-4
    # one open-loop plan (however long) does not follow the closed loop that closely
    from bayes_inverse.inference.observation_model import predict_window
    open_pred, _ = predict_window(sc, hidden, before, known, horizon=30)
    open_err = np.abs(open_pred.numpy() - episodes.windows[rows])[ok]
    assert open_err.mean() > 1000 * err.mean()


def test_a_window_alone_is_predicted_as_in_a_batch(intersection, episodes):
    sc, rows = intersection, _rows(episodes, 6)
    hidden, before, known = _inputs(sc, episodes, rows)
    hidden = hidden + torch.linspace(-0.02, 0.02, len(rows))[:, None].double()  # not all at the truth
    batched, info = rollout_window(sc, hidden, before, known)
    for i in (0, 3, 5):
        alone, one = rollout_window(sc, hidden[i : i + 1], before[i : i + 1], known[i : i + 1])
        torch.testing.assert_close(alone[0], batched[i], rtol=0, atol=1e-9)
        assert bool(one.converged[0]) == bool(info.converged[i])


def test_closed_loop_is_forward_only(intersection, episodes):
    sc, rows = intersection, _rows(episodes, 2)
    hidden, before, known = _inputs(sc, episodes, rows)
    with pytest.raises(ValueError, match="forward only"):
        rollout_window(sc, hidden.requires_grad_(), before, known)
    mean, std = feature_statistics(episodes.windows)
    model = StructuredVAE(sc, VAEConfig(latent_dim=2, prediction="closed_loop"), mean, std)
    windows = torch.as_tensor(episodes.windows[rows], dtype=torch.float32)
    with pytest.raises(ValueError, match="closed_loop"):
        model.elbo(windows, before, known)
    with torch.no_grad():
        pred, info = model.predict(hidden.detach(), before, known)
    assert pred.shape == windows.shape and info.converged.shape == (len(rows),)


def test_the_prediction_is_validated_and_kept_in_the_config(intersection, episodes, tmp_path):
    mean, std = feature_statistics(episodes.windows)
    with pytest.raises(ValueError, match="prediction must be one of"):
        StructuredVAE(intersection, VAEConfig(latent_dim=2, prediction="closed"), mean, std)
    cfg = VAEConfig(latent_dim=2, prediction="closed_loop")
    assert VAEConfig.from_dict(cfg.to_dict()) == cfg
    assert VAEConfig.from_dict({k: v for k, v in VAEConfig().to_dict().items() if k != "prediction"}).prediction == "open_loop"
    # a report's reference depends on the prediction; the open loop's key is the one cached before
    path = tmp_path / "d.npz"
    episodes.save(path)
    keys = [reference_key(StructuredVAE(intersection, dataclasses.replace(cfg, prediction=p), mean, std), str(path), 0, 10, 5, 5)
            for p in ("open_loop", "closed_loop", "closed_loop_braking")]
    assert "prediction" not in keys[0] and keys[1]["prediction"] == "closed_loop"
    assert keys[2]["prediction"] == "closed_loop_braking"


def test_closed_loop_likelihood_peaks_at_the_truth(intersection, episodes):
    sc, rows = intersection, _rows(episodes, 6)
    hidden, before, known = _inputs(sc, episodes, rows)
    mean, std = feature_statistics(episodes.windows)
    model = StructuredVAE(sc, VAEConfig(latent_dim=2, likelihood_variance=0.1, prediction="closed_loop"), mean, std)
    offsets = torch.tensor([[0.0, 0.0], [0.02, 0.0], [-0.02, 0.0], [0.0, 0.02], [0.0, -0.02]], dtype=torch.float64)
    ll = log_likelihood(model, hidden[:, None] + offsets, torch.as_tensor(episodes.windows[rows]), before, known)
    fine = torch.isfinite(ll).all(-1)
    assert fine.sum() >= len(rows) - 1
    assert (ll[fine, 0] >= ll[fine, 1:].max(-1).values).all()


def test_the_braking_closed_loop_counts_rollouts_whose_re_plans_failed(intersection, episodes):
    """With ``closed_loop_braking`` a rollout whose re-plans failed (the players braked, as the
    episodes' simulation does) is a prediction; with ``closed_loop`` it is not. The windows are
    the same."""
    sc, rows = intersection, _rows(episodes, 4)
    hidden, before, known = _inputs(sc, episodes, rows)
    mean, std = feature_statistics(episodes.windows)
    opts = SolverOptions(max_iter=2, retry=False)  # every re-plan fails: the players brake
    out = []
    for p in ("closed_loop", "closed_loop_braking"):
        model = StructuredVAE(sc, VAEConfig(latent_dim=2, prediction=p), mean, std)
        with torch.no_grad():
            out.append(model.predict(hidden, before, known, solver_options=opts))
    (strict, r0), (braking, r1) = out
    assert (r0.fallback_steps == sc.window).all() and not r0.converged.any()
    assert r1.converged.all()
    torch.testing.assert_close(strict, braking, rtol=0, atol=0)
    torch.testing.assert_close(r0.fallback_steps, r1.fallback_steps, rtol=0, atol=0)
    # with converging re-plans the two agree
    with torch.no_grad():
        a, ra = StructuredVAE(sc, VAEConfig(latent_dim=2, prediction="closed_loop"), mean, std).predict(hidden, before, known)
        b, rb = StructuredVAE(sc, VAEConfig(latent_dim=2, prediction="closed_loop_braking"), mean, std).predict(hidden, before, known)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert rb.converged.all() and torch.equal(ra.converged, ra.fallback_steps == 0)
