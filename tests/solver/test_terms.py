"""Closed-form derivatives of every cost and constraint term against autograd."""
import pytest
import torch
from bayes_inverse.solver import (
    CollisionHinge,
    ControlEffort,
    GapHinge,
    RelativeTracking,
    SmoothMax,
    Tracking,
    box,
    half_plane,
)
from bayes_inverse.solver.terms import Var, us, xs
from torch.autograd.functional import hessian, jacobian


def _check_cost(term, y, theta):
    v, g, H = term.derivatives(y, theta)
    B, T, k = y.shape
    for b in range(B):
        for t in range(T):
            f = lambda yy: term.derivatives(yy.view(1, 1, k), theta[b : b + 1])[0].sum()  # noqa: E731
            torch.testing.assert_close(g[b, t], jacobian(f, y[b, t]))
            torch.testing.assert_close(H[b, t], hessian(f, y[b, t]))
            torch.testing.assert_close(v[b, t], f(y[b, t]))


def test_tracking_and_effort():
    torch.manual_seed(0)
    theta = torch.randn(2, 3)
    _check_cost(Tracking(2.0, vars=xs(0, 0, 1), target=(0, 2)), torch.randn(2, 3, 2), theta)
    _check_cost(ControlEffort(0.1, vars=us(1, 0, 1)), torch.randn(2, 3, 2), theta)
    _check_cost(RelativeTracking(0.5, a=xs(0, 0), b=xs(1, 0), offset=(1,)), torch.randn(2, 3, 2), theta)


def test_scaled_term_is_multiplied_by_its_theta_entry():
    theta = torch.tensor([[0.3, 0.25]])
    y = torch.randn(1, 2, 1)
    plain = Tracking(1.0, vars=xs(0, 0), target=(0,))
    scaled = Tracking(1.0, vars=xs(0, 0), target=(0,), scale=1)
    for a, b in zip(plain.derivatives(y, theta), scaled.derivatives(y, theta)):
        torch.testing.assert_close(0.25 * a, b)


def test_collision_hinge_inside_and_outside_the_threshold():
    term = CollisionHinge(400.0, a=xs(0, 0, 1), b=xs(1, 0, 1), distance=0.1825, eps=1e-4)
    theta = torch.zeros(3, 1)
    near = torch.tensor([[[0.0, 0.0, 0.05, 0.03]], [[0.1, 0.1, 0.0, 0.05]], [[0.0, 0.0, -0.1, 0.12]]])
    _check_cost(term, near, theta)
    v, g, H = term.derivatives(torch.tensor([[[0.0, 0.0, 0.5, 0.5]]]), theta[:1])
    assert v.item() == 0 and g.abs().max() == 0 and H.abs().max() == 0
    one_d = CollisionHinge(1.0, a=xs(0, 0), b=xs(1, 0), distance=2.0)
    _check_cost(one_d, torch.tensor([[[0.3, 1.2]], [[1.0, -0.4]]]), theta[:2])


def test_gap_hinge_is_one_sided():
    term = GapHinge(2.0, front=xs(0, 0), rear=xs(1, 0), distance=8.0)
    theta = torch.zeros(3, 1)
    _check_cost(term, torch.tensor([[[10.0, 5.0]], [[3.0, 4.0]], [[20.0, 14.0]]]), theta)
    v = term.value(torch.tensor([[[30.0, 10.0], [10.0, 30.0]]]), theta[:1])
    assert v[0, 0] == 0 and v[0, 1] == 2.0 * 28.0**3  # the rear vehicle ahead is penalized


def test_constraint_terms():
    torch.manual_seed(1)
    theta = torch.zeros(2, 1)
    y = torch.randn(2, 3, 2) * 0.2
    for term in (
        SmoothMax(vars=xs(0, 0, 1), A=((-1.0, 0.0), (0.0, -1.0)), b=(-0.08, -0.08), sharpness=5.0),
        half_plane(xs(0, 0, 1), (1.0, -2.0), 0.3),
    ):
        c, J = term.evaluate(y, theta)
        lam = torch.rand(2, 3, term.size)
        for b in range(2):
            for t in range(3):
                f = lambda yy: term.evaluate(yy.view(1, 1, 2), theta[:1])[0].view(-1)  # noqa: E731
                torch.testing.assert_close(J[b, t], jacobian(f, y[b, t]))
                if not term.linear:
                    Hc = term.contract_hessian(y, theta, lam)[b, t]
                    ref = hessian(lambda yy: (lam[b, t] * f(yy)).sum(), y[b, t])
                    torch.testing.assert_close(Hc, ref)


def test_box_builds_finite_sides_only():
    v = Var(0, "x", 2)
    assert box(v) is None
    two = box(v, -0.2, 0.2)
    c, _ = two.evaluate(torch.tensor([[[0.1]]]), torch.zeros(1, 1))
    torch.testing.assert_close(c, torch.tensor([[[0.3, 0.1]]]))
    assert box(v, upper=1.0).size == 1
    with pytest.raises(ValueError, match="exceeds upper"):
        box(v, 1.0, 0.0)


def test_term_validation():
    with pytest.raises(ValueError, match="as many targets"):
        Tracking(vars=xs(0, 0, 1), target=(0,))
    with pytest.raises(ValueError, match="control variables only"):
        ControlEffort(vars=xs(0, 0))
    with pytest.raises(ValueError, match="distance must be positive"):
        CollisionHinge(a=xs(0, 0), b=xs(1, 0), distance=0.0)
    with pytest.raises(ValueError, match="kind must be"):
        Var(0, "q", 0)
