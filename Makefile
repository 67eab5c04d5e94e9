# Two commands for a fresh machine: `make demo` and `make test`.
# Setup pins torch to 2.13.0 first (a CPU wheel on this machine), then installs
# everything else from pyproject.toml; no resolver can pull a newer CUDA build.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.collage-installed
# openpi's client from PyPI for tests/test_serve.py: it pins numpy<2 (the main venv has 2),
# and its wheel forgets typing_extensions, so it gets a venv of its own.
OPENPI_VENV := .venv-openpi
OPENPI_STAMP := $(OPENPI_VENV)/.installed

.PHONY: demo test lint setup libero openpi-client clean-venv

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev,sim,ray]'
	touch $(STAMP)

setup: $(STAMP)

$(OPENPI_STAMP): Makefile
	test -x $(OPENPI_VENV)/bin/python || $(PY) -m venv $(OPENPI_VENV)
	$(OPENPI_VENV)/bin/python -m pip install -q 'openpi-client==0.1.2' typing_extensions
	touch $(OPENPI_STAMP)

openpi-client: $(OPENPI_STAMP)

# LIBERO beside torch 2.13.0: its own --no-deps install step (a pip extra cannot say
# --no-deps); seconds when already installed. See docs/libero.md.
libero: $(STAMP)
	$(BIN)/python -m collage.envs.libero

demo: $(STAMP)
	$(BIN)/collage demo

test: $(STAMP) libero $(OPENPI_STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean-venv:
	rm -rf $(VENV) $(OPENPI_VENV)
