import pytest


@pytest.fixture(scope="module")
def cli():
    """The study's command line (``evaluate.py`` runs ``bayes_inverse.evaluation.command.main``)."""
    from bayes_inverse.evaluation import command

    return command
