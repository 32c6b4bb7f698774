# The two commands a new user needs: `make demo` and `make test`. Both create .venv (Python 3.12) and
# install the project first.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PYTHON ?= $(shell PYENV_VERSION=3.12.1 pyenv which python 2>/dev/null || command -v python3.12 || command -v python3)

export DAGSTER_HOME ?= $(CURDIR)/data/dagster_home
export HF_HUB_OFFLINE := 1
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: demo test test-fast dev bench install clean-data

$(PY):
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else "Python >= 3.12 is required; found " + sys.version.split()[0] + " at " + sys.executable + ". Set PYTHON=/path/to/python3.12")'
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --progress-bar off -e '.[test]'
	touch $@

install: $(STAMP)

demo: install
	$(PY) -m pipelines.cli demo

test: install
	$(PY) -m pytest -q

test-fast: install
	$(PY) -m pytest -q -m "not slow"

dev: install
	@$(PY) -m pipelines.cli init-instance >/dev/null
	$(VENV)/bin/dagster dev -w workspace.yaml

bench: install
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean-data:
	rm -rf data
