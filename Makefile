# deflow-pipeline: every target creates the virtual environment first if needed.
#   make demo | make test | make preprocess DATASET=av2 SPLIT=val JOBS=8
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
# The torch build: the default takes PyPI's (CPU-only where a local CPU wheel is configured). For a CUDA
# cluster pass your PyTorch index, e.g. make install TORCH_PIP_ARGS="--index-url <pytorch-cuda-index>".
TORCH ?= torch==2.13.0
TORCH_PIP_ARGS ?=

DATASET ?= av2-sample
SPLIT ?= val
JOBS ?= 1
SHARD ?= 0/1
CONFIG ?=
STORE ?=
PYTEST_ARGS ?= -n 2

CLI = $(BIN)/deflow-pipeline $(if $(STORE),--store $(STORE))
CONFIG_ARG = $(if $(CONFIG),--config $(CONFIG))

.PHONY: install test lint preprocess synth train demo artifacts bench clean

install: $(VENV)/.installed

# torch first: installing av2 into an environment without torch would pull a multi-GB CUDA build.
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH_PIP_ARGS) "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $@

test: install
	$(BIN)/python -m pytest $(PYTEST_ARGS)

lint: install
	$(BIN)/ruff check src tests bench

preprocess: install
	$(CLI) preprocess --dataset $(DATASET) --split $(SPLIT) --jobs $(JOBS) --shard $(SHARD) $(CONFIG_ARG)

artifacts: install
	$(CLI) artifacts

DEMO_JOBS ?= 2

# The demo: synthetic AV2 logs -> frame pairs (plus the real AV2 excerpt). Train and eval join as they land.
demo: install
	$(CLI) synth --dataset demo --jobs $(DEMO_JOBS)
	$(CLI) preprocess --dataset demo --split train --jobs $(DEMO_JOBS)
	$(CLI) preprocess --dataset demo --split val --jobs $(DEMO_JOBS)
	$(CLI) preprocess --dataset av2-sample --split val
	$(CLI) train --config pipelines/demo.yaml
	$(CLI) artifacts
	@echo "demo done (store: $(or $(STORE),artifacts)): synthetic AV2 logs in synth/, HDF5 frame pairs in preprocess/,"
	@echo "the trained demo DeFlow in train/<id>/checkpoints/ with its metrics.jsonl. Evaluation is not part of the demo yet."

synth: install
	$(CLI) synth --dataset $(DATASET) --jobs $(JOBS)

TRAIN_CONFIG ?= pipelines/demo.yaml
train: install
	$(CLI) train --config $(or $(CONFIG),$(TRAIN_CONFIG))

bench: install
	$(BIN)/python bench/preprocess.py
	$(BIN)/python bench/synth.py
	$(BIN)/python bench/model.py

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache
