"""The architecture's import rules, read from the source (``ast``), not by importing it.

Layers, lowest first: ``bayes_inverse.seeding`` / ``bayes_inverse.cli`` (helpers every layer may
use) < ``solver`` < ``envs`` < ``inference`` < ``agents`` < ``evaluation``. A module may import
its own layer and the layers below it, never one above. Within ``inference`` the run-time
modules (the model, belief, MLE, checkpoints, observation model) import neither
``inference.training``, ``inference.empirical_bayes`` nor ``inference.quality``. No module of the
library imports ``research``, and no two modules import each other, directly or through others
(function-level imports count; imports under ``if TYPE_CHECKING:`` do not).

The root folders install under ``bayes_inverse`` by the ``package-dir`` mapping of
``pyproject.toml``; the check reads that mapping, so ``bayes_inverse.inference.belief`` is found
in ``inference/belief.py`` as the installed package finds it. ``bayes_inverse/__init__.py``
registers the environments and is the one module allowed to import ``envs`` from the helpers'
folder.
"""
from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("base", "solver", "envs", "inference", "agents", "evaluation")
INFERENCE_ROOMS = ("training", "empirical_bayes", "quality")


def package_dirs(root: Path) -> dict[str, Path]:
    """The ``package-dir`` mapping of ``pyproject.toml``: import name -> folder."""
    cfg = tomllib.loads((root / "pyproject.toml").read_text())
    return {name: root / folder for name, folder in cfg["tool"]["setuptools"]["package-dir"].items()}


def library_modules(root: Path) -> dict[str, Path]:
    """Every module of the installed package: dotted name -> file."""
    dirs = package_dirs(root)
    modules: dict[str, Path] = {}
    for name, folder in dirs.items():
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("").parts
            if any(p == "__pycache__" for p in rel):
                continue
            # a file in a subfolder that is mapped on its own belongs to that package's entry
            dotted = ".".join((name, *rel))
            if dotted.endswith(".__init__"):
                dotted = dotted[: -len(".__init__")]
            modules.setdefault(dotted, path)
    return modules


def layer_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "bayes_inverse":
        return None
    if len(parts) == 1 or parts[1] in ("seeding", "cli"):
        return "base"
    return parts[1] if parts[1] in LAYERS else None


def is_runtime_inference(module: str) -> bool:
    parts = module.split(".")
    return parts[:2] == ["bayes_inverse", "inference"] and (len(parts) < 3 or parts[2] not in INFERENCE_ROOMS)


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            t = node.test
            name = t.id if isinstance(t, ast.Name) else t.attr if isinstance(t, ast.Attribute) else None
            if name == "TYPE_CHECKING":
                for sub in node.body:
                    skip.update(id(n) for n in ast.walk(sub))
    return skip


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, int]]:
    """The library modules (and ``research...`` names) that ``module`` imports, with line numbers."""
    tree = ast.parse(path.read_text(), filename=str(path))
    skip = _type_checking_nodes(tree)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: list[tuple[str, int]] = []

    def add(name: str, line: int) -> None:
        # the longest prefix that is a module (``bayes_inverse.envs.core.BatchedSimulation`` -> the module)
        parts = name.split(".")
        for k in range(len(parts), 0, -1):
            cand = ".".join(parts[:k])
            if cand in modules or cand.split(".")[0] == "research":
                found.append((cand, line))
                return

    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for a in node.names:
                add(a.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for a in node.names:  # ``from pkg import submodule`` imports the submodule
                sub = f"{target}.{a.name}"
                add(sub if sub in modules else target, node.lineno)
    return found


def violations(root: Path) -> list[str]:
    """Every broken rule in the tree at ``root``, one line each (empty: the rules hold)."""
    modules = library_modules(root)
    graph: dict[str, set[str]] = {m: set() for m in modules}
    out: list[str] = []
    for mod, path in modules.items():
        where = path.relative_to(root)
        mine = layer_of(mod)
        for target, line in imports_of(mod, path, modules):
            if target.split(".")[0] == "research":
                out.append(f"{where}:{line}: {mod} imports {target} (nothing in the library imports research/)")
                continue
            if target == mod:
                continue
            graph[mod].add(target)
            theirs = layer_of(target)
            if mod == "bayes_inverse" and target.startswith("bayes_inverse.envs"):
                continue  # the package root registers the environments
            if mine in LAYERS and theirs in LAYERS and LAYERS.index(theirs) > LAYERS.index(mine):
                out.append(f"{where}:{line}: {mod} ({mine}) imports {target} ({theirs}), a layer above it")
            if is_runtime_inference(mod) and not is_runtime_inference(target) and theirs == "inference":
                out.append(f"{where}:{line}: run-time {mod} imports {target} (training, empirical_bayes and "
                           f"quality build on the run-time model, not the other way round)")
    out += [f"import cycle: {' -> '.join(c)}" for c in cycles(graph)]
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each as a cycle of names."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_library_keeps_its_layers():
    assert violations(ROOT) == []


def test_the_check_sees_every_layer_through_the_mapping():
    modules = library_modules(ROOT)
    for name in ("bayes_inverse.seeding", "bayes_inverse.solver.interior_point", "bayes_inverse.envs.core",
                 "bayes_inverse.inference.belief", "bayes_inverse.inference.training.train", "bayes_inverse.agents.planners",
                 "bayes_inverse.evaluation.harness"):
        assert name in modules, name
    belief = imports_of("bayes_inverse.inference.belief", modules["bayes_inverse.inference.belief"], modules)
    assert "bayes_inverse.seeding" in {t for t, _ in belief}


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    mapping = {"bayes_inverse": "bayes_inverse", "bayes_inverse.solver": "solver", "bayes_inverse.envs": "envs",
               "bayes_inverse.inference": "inference", "bayes_inverse.agents": "agents"}
    (tmp_path / "pyproject.toml").write_text(
        "[tool.setuptools]\npackage-dir = { " + ", ".join(f'"{k}" = "{v}"' for k, v in mapping.items()) + " }\n")
    for folder in mapping.values():
        (tmp_path / folder).mkdir(exist_ok=True)
        (tmp_path / folder / "__init__.py").write_text("")
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return tmp_path


@pytest.mark.parametrize("files, expected", [
    ({"solver/game.py": "from bayes_inverse.envs.core import Sim\n", "envs/core.py": "Sim = 1\n"}, "a layer above"),
    ({"solver/game.py": "def f():\n    from bayes_inverse.agents import planners\n", "agents/planners.py": ""}, "a layer above"),
    ({"inference/belief.py": "from .training.train import x\n", "inference/training/__init__.py": "",
      "inference/training/train.py": "x = 1\n"}, "run-time"),
    ({"envs/core.py": "import research.study\n"}, "research"),
    ({"envs/a.py": "from . import b\n", "envs/b.py": "def f():\n    from .a import g\n"}, "import cycle"),
])
def test_the_check_fails_on_a_planted_violation(tmp_path, files, expected):
    found = violations(_tree(tmp_path, files))
    assert len(found) == 1 and expected in found[0], found


def test_type_checking_imports_and_downward_imports_pass(tmp_path):
    files = {"envs/core.py": "from bayes_inverse.solver import game\n", "solver/game.py": "",
             "solver/terms.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from bayes_inverse.envs import core\n"}
    assert violations(_tree(tmp_path, files)) == []
