"""Output helper shared by the benchmark scripts (run as ``python benchmarks/<name>.py``,
which puts this folder on ``sys.path``)."""
from __future__ import annotations

import json


def emit(result: dict, path: str | None = None) -> None:
    """Print ``result`` as indented JSON, and write the same text to ``path`` if given."""
    text = json.dumps(result, indent=1)
    if path:
        with open(path, "w") as f:
            f.write(text)
    print(text)
