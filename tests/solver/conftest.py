import pytest
import torch


@pytest.fixture(autouse=True)
def float64_default():
    """Solver tests build their tensors in float64 (the solver's working precision)."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)
