import pytest
import torch


@pytest.fixture(scope="session")
def same_modes():
    """``same_modes(model, rec_a, rec_b, windows)``: two highway fits (records of
    ``fit_empirical_prior``) on the same ``windows`` windows agree mode by mode.

    Each fit has two modes (centres more than 4 m/s apart: the highway's are 6 and 14 m/s);
    their weights, ordered by centre, differ by at most three standard errors of a share over
    the windows, ``3 sqrt(w (1 - w) / windows)``, and their centres by at most three standard
    errors of a mode's mean speed, ``3 sigma / sqrt(w windows)`` with the scenario's spread of
    desired speeds within a mode (``sigma`` = 1 m/s). A fit collapsed onto one speed fails."""

    def modes(model, rec):
        w = torch.tensor(rec["prior"]["weights"], dtype=torch.float64)
        c = model.decode(torch.tensor(rec["prior"]["means"]).float()).flatten().double()
        order = c.argsort()
        return w[order], c[order]

    def check(model, rec_a, rec_b, windows, sigma=1.0):
        (wa, ca), (wb, cb) = modes(model, rec_a), modes(model, rec_b)
        assert ca[1] - ca[0] > 4 and cb[1] - cb[0] > 4, (ca, cb)
        w = (wa + wb) / 2
        assert ((wa - wb).abs() <= 3 * torch.sqrt(w * (1 - w) / windows)).all(), (wa, wb)
        assert ((ca - cb).abs() <= 3 * sigma / torch.sqrt(w * windows)).all(), (ca, cb)
        return (wa, ca), (wb, cb)

    check.modes = modes
    return check
