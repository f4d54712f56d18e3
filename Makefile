# Set-up and entry points. `make run` and `make test` work on a fresh machine: they create the
# virtual environment and install everything the project needs first.
VENV ?= .venv
PY := $(VENV)/bin/python
# CPU build of torch (this is the build that lies on the project machines' disk); override
# with e.g. `make TORCH_SPEC=torch test` where a GPU build is wanted.
TORCH_SPEC ?= torch==2.13.0

.PHONY: setup run test test-all lint docs bench clean

$(VENV)/.installed: pyproject.toml Makefile
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q "$(TORCH_SPEC)"
	$(VENV)/bin/pip install -q -e ".[dev,docs,render,ray,highway,rl]"
	touch $@

setup: $(VENV)/.installed

run: setup
	$(PY) evaluate.py --quick

# What CI runs: lint, the docs build (warnings are errors), then the tests, the layer rules
# (tests/test_layers.py) and every Python block of README.md and docs/ (Sybil).
test: setup lint docs
	$(PY) -m pytest -q -rs --durations=15

test-all: setup
	$(PY) -m pytest -q -rs --durations=15 -m "slow or not slow"

lint: setup
	$(VENV)/bin/ruff check .

docs: setup
	$(VENV)/bin/sphinx-build -W --keep-going -q -b html docs docs/_build/html

bench: setup
	$(PY) benchmarks/solver.py
	$(PY) benchmarks/envs.py
	$(PY) benchmarks/inference.py
	$(PY) benchmarks/agents.py
	$(PY) benchmarks/rl.py
	$(PY) benchmarks/evaluate.py

clean:
	rm -rf $(VENV) build *.egg-info docs/_build
