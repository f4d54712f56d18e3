"""The bijective decoder (``VAEConfig.decoder = "flow"``, ``inference/flow_decoder.py``)."""
import math

import numpy as np
import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.inference.checkpoints import load_model, save_model
from bayes_inverse.inference.flow_decoder import CouplingFlow
from bayes_inverse.inference.train import TrainConfig, feature_statistics, train
from bayes_inverse.inference.vae import StructuredVAE, VAEConfig


def _perturbed(flow: CouplingFlow, seed: int = 0, scale: float = 0.3) -> CouplingFlow:
    """The flow with random weights (at initialization every layer is the same map for all inputs)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in flow.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return flow


@pytest.mark.parametrize("dim", [1, 2, 5])
def test_the_flow_is_a_bijection_with_a_positive_jacobian(dim):
    flow = _perturbed(CouplingFlow(dim, layers=4, hidden=(16,))).double()
    z = 2 * torch.randn(300, dim, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    a = flow(z)
    torch.testing.assert_close(flow.inverse(a), z, rtol=0, atol=1e-8)
    for x in z[:10]:  # orientation-preserving and never singular: no latent direction is dropped
        jac = torch.autograd.functional.jacobian(lambda v: flow(v[None])[0], x)
        assert torch.linalg.det(jac) > 1e-6
    assert flow(z.view(3, 100, dim)).shape == (3, 100, dim)  # leading axes are kept
    # the image is all of R^dim: far points have preimages too
    far = torch.linspace(-50, 50, 7, dtype=torch.float64)[:, None].expand(7, dim)
    torch.testing.assert_close(flow(flow.inverse(far)), far, rtol=0, atol=1e-8)


def test_bad_flow_arguments_are_refused():
    for kwargs, msg in [({"dim": 0}, "dim must be"), ({"dim": 2, "layers": 0}, "layers must be"),
                        ({"dim": 2, "terms": 0}, "terms must be"), ({"dim": 2, "bound": 0.0}, "bound must be")]:
        with pytest.raises(ValueError, match=msg):
            CouplingFlow(**kwargs)
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 2\), got \(4, 3\)"):
        CouplingFlow(2)(torch.zeros(4, 3))


@pytest.fixture(scope="module")
def intersection():
    return make_scenario("intersection")


def test_a_flow_vae_decodes_onto_the_whole_box(intersection):
    torch.manual_seed(0)
    model = StructuredVAE(intersection, VAEConfig(latent_dim=2, decoder="flow", decoder_hidden=(16,)))
    _perturbed(model.decoder, scale=0.1)
    lo, hi = model.box_low, model.box_high
    u = torch.rand(200, 2, generator=torch.Generator().manual_seed(3))
    theta = lo + (hi - lo) * (0.02 + 0.96 * u)  # anywhere in the box, off the edges
    z = model.latent_of(theta)
    torch.testing.assert_close(model.decode(z), theta, rtol=0, atol=2e-4)
    prior = model.decode(torch.randn(4000, 2, generator=torch.Generator().manual_seed(4)))
    assert torch.linalg.eigvalsh(torch.cov(prior.T.double())).min() > 1e-3  # two-dimensional, not a curve
    with pytest.raises(ValueError, match="strictly inside the box"):
        model.latent_of(hi[None])


def test_bad_decoder_settings_are_refused(intersection):
    with pytest.raises(ValueError, match="latent_dim must be 2, got 16"):
        StructuredVAE(intersection, VAEConfig(decoder="flow"))
    with pytest.raises(ValueError, match="decoder must be one of"):
        StructuredVAE(intersection, VAEConfig(decoder="realnvp"))
    with pytest.raises(ValueError, match="needs a one-to-one decoder"):
        StructuredVAE(intersection, VAEConfig()).latent_of(torch.zeros(1, 2))


def test_the_flow_elbo_trains_both_networks_and_a_window_is_its_own_problem(highway, highway_data, batch):
    torch.manual_seed(0)
    mean, std = feature_statistics(highway_data.windows)
    model = StructuredVAE(highway, VAEConfig(latent_dim=1, decoder="flow"), mean, std)
    w, before, theta = batch(highway_data, np.arange(0, 160, 20))
    eps = torch.randn(len(w), 1, generator=torch.Generator().manual_seed(5))
    terms = model.elbo(w, before, theta, eps=eps)
    assert terms.converged.all() and math.isfinite(float(terms.loss.detach()))
    terms.loss.backward()
    for net in (model.encoder, model.decoder):
        g = torch.cat([p.grad.flatten() for p in net.parameters()])
        assert torch.isfinite(g).all() and g.abs().sum() > 0
    alone = model.elbo(w[2:3], before[2:3], theta[2:3], eps=eps[2:3])
    torch.testing.assert_close(alone.reconstruction, terms.reconstruction[2:3], rtol=1e-5, atol=1e-6)


def test_training_with_a_flow_decoder_saves_and_loads_it(tmp_path, highway, highway_data):
    path = highway_data.save(tmp_path / "hw.npz")
    out = train(TrainConfig(str(path), epochs=1, batch_size=64, val_windows=32, decoder="flow"), tmp_path / "run",
                progress=False)
    assert math.isfinite(out["history"][-1]["val_loss"])
    model = load_model(out["model_path"])
    assert model.config.decoder == "flow" and model.config.latent_dim == highway.hidden_dim
    z = torch.randn(50, 1, generator=torch.Generator().manual_seed(6))
    save_model(model, tmp_path / "again.pt")
    torch.testing.assert_close(load_model(tmp_path / "again.pt").decode(z), model.decode(z))
