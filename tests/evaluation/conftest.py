import pytest


@pytest.fixture(scope="module")
def cli():
    """The study's command line (``evaluate.py`` runs ``bayes_inverse.evaluation.command.main``)."""
    from bayes_inverse.evaluation import command

    return command


@pytest.fixture(scope="session")
def st_bp_run(tmp_path_factory):
    """A tiny St-BP study (its GT beside it, 4 trials, 2 chunks), shared by the report tests."""
    from bayes_inverse.evaluation import study

    out = tmp_path_factory.mktemp("st_bp") / "run"
    study.run_study(study.EvalConfig("intersection", ("St-BP",), trials=4, seed=3, chunk_size=2, figures=False), out,
                    progress=False)
    return out
