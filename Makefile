# Set-up and entry points. `make run` and `make test` work on a fresh machine: they create the
# virtual environment and install everything the project needs first.
VENV ?= .venv
PY := $(VENV)/bin/python
# CPU build of torch (this is the build that lies on the project machines' disk); override
# with e.g. `make TORCH_SPEC=torch test` where a GPU build is wanted.
TORCH_SPEC ?= torch==2.13.0

.PHONY: setup run test test-all bench clean

$(VENV)/.installed: pyproject.toml Makefile
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q "$(TORCH_SPEC)"
	$(VENV)/bin/pip install -q -e ".[dev,render,ray,highway,rl]"
	touch $@

setup: $(VENV)/.installed

run: setup
	$(PY) evaluate.py --quick

test: setup
	$(PY) -m pytest -q

test-all: setup
	$(PY) -m pytest -q -m "slow or not slow"

bench: setup
	$(PY) benchmarks/solver.py
	$(PY) benchmarks/envs.py
	$(PY) benchmarks/inference.py
	$(PY) benchmarks/evaluate.py

clean:
	rm -rf $(VENV) build *.egg-info
