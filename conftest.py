"""Every Python code block of README.md and docs/ (outside the research log) runs under pytest,
through Sybil: one namespace per file, blocks in order. A block preceded by
``<!-- skip: next "reason" -->`` is skipped with that reason (a long job); see docs/index.md."""
from sybil import Sybil
from sybil.parsers.myst import PythonCodeBlockParser, SkipParser

pytest_collect_file = Sybil(
    parsers=[PythonCodeBlockParser(), SkipParser()],
    patterns=["README.md", "docs/*.md", "docs/**/*.md"],
    excludes=["docs/research-log/*.md", "docs/_build/**"],
).pytest()
