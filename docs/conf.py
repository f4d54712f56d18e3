"""Sphinx configuration of the bayes-inverse-games documentation (Furo theme, MyST Markdown
pages, an API reference generated from the docstrings by autodoc with napoleon).

Build: ``make docs`` (``sphinx-build -W --keep-going -b html docs docs/_build/html``); CI builds
it with warnings as errors, so a broken link, cross-reference or docstring fails the build.
"""
from __future__ import annotations

import importlib.metadata

project = "bayes-inverse-games"
author = "bayes-inverse-games developers"
release = importlib.metadata.version("bayes-inverse-games")
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
]

source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]

myst_enable_extensions = ["colon_fence", "dollarmath", "deflist"]
myst_heading_anchors = 3

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_inherit_docstrings = False  # a Gymnasium method without a docstring of its own is not documented with Gymnasium's
# type hints name classes that several modules re-export (``bayes_inverse.solver.SolverOptions`` and
# ``bayes_inverse.solver.result.SolverOptions``): the ambiguity is harmless, the warning noise
suppress_warnings = ["ref.python"]
autodoc_default_options = {"members": True, "show-inheritance": False}
napoleon_google_docstring = True
napoleon_numpy_docstring = False

html_theme = "furo"
html_title = "bayes-inverse-games"
html_static_path: list[str] = []
