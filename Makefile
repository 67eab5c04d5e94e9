# Two commands for a fresh machine: `make demo` and `make test`.
# Setup pins torch to 2.13.0 first (a CPU wheel on this machine), then installs
# everything else from pyproject.toml; no resolver can pull a newer CUDA build.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.collage-installed

.PHONY: demo test lint setup libero clean-venv

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev,sim,ray]'
	touch $(STAMP)

setup: $(STAMP)

# LIBERO beside torch 2.13.0: its own --no-deps install step (a pip extra cannot say
# --no-deps); seconds when already installed. See docs/libero.md.
libero: $(STAMP)
	$(BIN)/python -m collage.envs.libero

demo: $(STAMP)
	$(BIN)/collage demo

test: $(STAMP) libero
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean-venv:
	rm -rf $(VENV)
