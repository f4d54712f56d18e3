import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cli():
    """``evaluate.py`` (not in the package) loaded as a module."""
    spec = importlib.util.spec_from_file_location("evaluate_cli_under_test", ROOT / "evaluate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
