import math

import pytest
import torch
from bayes_inverse.solver import DoubleIntegrator, KinematicBicycle, LinearDynamics, ProductDynamics
from torch.autograd.functional import hessian, jacobian


def test_bicycle_step_is_the_reference_reverse_euler_update():
    dyn = KinematicBicycle(dt=0.1, wheelbase=0.1)
    x = torch.tensor([0.1, -0.5, 0.15, 1.2])
    u = torch.tensor([0.05, 0.3])
    v1 = 0.15 + 0.05 * 0.1
    th1 = 1.2 + 0.15 / 0.1 * math.tan(0.3) * 0.1
    expected = torch.tensor([0.1 + math.cos(th1) * v1 * 0.1, -0.5 + math.sin(th1) * v1 * 0.1, v1, th1])
    torch.testing.assert_close(dyn.step(x, u), expected)


def test_bicycle_jacobians_and_curvature_match_autograd():
    torch.manual_seed(0)
    dyn = KinematicBicycle()
    x, u, p = torch.randn(5, 4) * 0.3, torch.randn(5, 2) * 0.3, torch.randn(5, 4)
    A, B = dyn.jacobians(x, u)
    R = dyn.contract_hessian(x, u, p)
    sup = list(dyn.hessian_support)
    for i in range(5):
        w = torch.cat((x[i], u[i]))
        f = lambda w: dyn.step(w[:4], w[4:])  # noqa: E731
        J = jacobian(f, w)
        torch.testing.assert_close(torch.cat((A[i], B[i]), -1), J)
        H = hessian(lambda w: (p[i] * f(w)).sum(), w)
        torch.testing.assert_close(R[i], H[sup][:, sup])
        mask = torch.ones(6, 6, dtype=torch.bool)
        mask[torch.tensor(sup)[:, None], torch.tensor(sup)[None, :]] = False
        assert H[mask].abs().max() == 0  # nothing outside the declared support


def test_double_integrator_is_exact_for_constant_acceleration():
    dyn = DoubleIntegrator(dim=1, dt=0.1)
    x = torch.tensor([[1.0, 2.0]])
    xs = dyn.rollout(x, torch.full((1, 10, 1), 0.5))
    t = 1.0
    torch.testing.assert_close(xs[0, -1], torch.tensor([1.0 + 2.0 * t + 0.25 * t * t, 2.0 + 0.5 * t]))
    planar = DoubleIntegrator(dim=2, dt=0.2)
    assert planar.state_dim == 4 and planar.control_dim == 2


def test_product_dynamics_concatenates_subsystems():
    d = ProductDynamics((KinematicBicycle(), DoubleIntegrator(1)))
    x = torch.randn(3, 6)
    u = torch.randn(3, 3)
    out = d.step(x, u)
    torch.testing.assert_close(out[:, :4], KinematicBicycle().step(x[:, :4], u[:, :2]))
    torch.testing.assert_close(out[:, 4:], DoubleIntegrator(1).step(x[:, 4:], u[:, 2:]))
    with pytest.raises(ValueError, match="expected state"):
        d.step(torch.randn(3, 5), u)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(state_lower=(0.0, 0.0)), "state_lower has 2 entries but the dimension is 4"),
        (dict(control_upper=(1.0, 2.0, 3.0)), "control_upper has 3 entries but the dimension is 2"),
        (dict(control_lower=(1.0, 1.0), control_upper=(0.0, 2.0)), "lower bound exceeds upper bound"),
        (dict(dt=-0.1), "must be positive"),
    ],
)
def test_bounds_are_checked_against_dimensions(kwargs, match):
    with pytest.raises(ValueError, match=match):
        KinematicBicycle(**kwargs)


def test_linear_dynamics_shape_checks():
    with pytest.raises(ValueError, match="A must be square"):
        LinearDynamics(torch.zeros(2, 3), torch.zeros(2, 1))
    with pytest.raises(ValueError, match="B must be"):
        LinearDynamics(torch.eye(2), torch.zeros(3, 1))
