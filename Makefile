# nightmare-jax: one-command setup. `make test` and `make run` create .venv (Python 3.12) if missing.
VENV ?= .venv
PY := $(VENV)/bin/python
# Python >= 3.12 is needed for jax 0.11 (design.md §7); pyenv's 3.12.1 where present.
PYTHON312 ?= $(shell PYENV_VERSION=3.12.1 pyenv which python3.12 2>/dev/null || command -v python3.12 || command -v python3)
ARGS ?=

.PHONY: install test test-all lint format run bench clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON312) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	touch $@

install: $(VENV)/.installed

# `make test` (and CI) runs the default tier; `make test-all` adds the @pytest.mark.slow tier
# (option equivalences, diagnostic tools, one-time fidelity checks: tests/conftest.py).
test: $(VENV)/.installed
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder

test-all: $(VENV)/.installed
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder --run-slow

lint: $(VENV)/.installed
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: $(VENV)/.installed
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

run: $(VENV)/.installed
	$(PY) -m experiments.run env=car_circle1 $(ARGS)

# The look-ahead benchmark (issue 5's tables): preset=quick (< 2 min on a CPU) unless ARGS says
# otherwise, e.g. make bench ARGS="preset=full out=benchmarks/results/mine.json".
bench: $(VENV)/.installed
	$(PY) -m experiments.bench_lookahead $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .jax_cache
