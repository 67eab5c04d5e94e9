# Two commands for a fresh machine: `make demo` and `make test`.
# Setup pins torch to 2.13.0 first (a CPU wheel on this machine), then installs
# everything else from pyproject.toml; no resolver can pull a newer CUDA build.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.collage-installed

.PHONY: demo test lint setup libero interop clean-venv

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

# The readers tests/test_export.py checks exports with (docs/deploy-export.md):
# robomimic 0.3.0 with --no-deps into a folder of its own (its SequenceDataset needs only
# torch, h5py, numpy, tqdm and termcolor, all here; its declared torchvision is not
# installable beside torch 2.13.0, and a folder keeps it off the project's import path),
# and LeRobot's standalone dataset package in a venv of its own: lerobot-dataset pins av,
# numpy, packaging and huggingface-hub below the project's and imports torchvision, whose
# only builds here are CUDA ones (torch 2.14.1 + torchvision 0.29.1, ~6 GB).
INTEROP := $(VENV)/interop
ROBOMIMIC_STAMP := $(INTEROP)/.robomimic-0.3.0
LEROBOT_STAMP := $(INTEROP)/.lerobot-dataset-0.4.4

$(ROBOMIMIC_STAMP): $(STAMP)
	$(BIN)/python -m pip install -q --no-deps --target $(INTEROP)/robomimic-0.3.0 robomimic==0.3.0
	touch $@

$(LEROBOT_STAMP): $(STAMP)
	test -x $(INTEROP)/lerobot/bin/python || $(PY) -m venv $(INTEROP)/lerobot
	$(INTEROP)/lerobot/bin/python -m pip install -q torch==2.14.1 torchvision==0.29.1 \
		lerobot-dataset==0.4.4
	touch $@

interop: $(ROBOMIMIC_STAMP) $(LEROBOT_STAMP)

demo: $(STAMP)
	$(BIN)/collage demo

test: $(STAMP) libero interop
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean-venv:
	rm -rf $(VENV)
