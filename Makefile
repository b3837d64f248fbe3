# deflow-pipeline: every target creates the virtual environment first if needed.
#   make demo | make test | make preprocess DATASET=av2 SPLIT=val JOBS=8
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
# The torch build: the default takes PyPI's (CPU-only where a local CPU wheel is configured). For a CUDA
# cluster pass your PyTorch index, e.g. make install TORCH_PIP_ARGS="--index-url <pytorch-cuda-index>".
TORCH ?= torch==2.13.0
TORCH_PIP_ARGS ?=

# DATASET/SPLIT: given, they override a config's; not given, a CONFIG's own dataset and split count (without a
# CONFIG, preprocess defaults to the AV2 excerpt's val split). SET: config overrides, e.g. SET="learning_rate=2e-4"
# (a,b sweeps: a run per value; pipeline: SET="train.learning_rate=2e-4"). DRY_RUN=1: print what it would do, either backend.
DATASET ?=
SPLIT ?=
SET ?=
DRY_RUN ?=
JOBS ?= 1
SHARD ?= 0/1
CONFIG ?=
STORE ?=
# loadfile: a test file runs on one worker, so the SLURM tests share one local cluster (its ports are fixed);
# --no-loadscope-reorder: the files in tests/conftest.py's order, longest first (xdist would order them by test count);
# --durations: the 15 slowest tests are listed at the end, where a slower suite shows first
PYTEST_ARGS ?= -n 2 --dist loadfile --no-loadscope-reorder --durations=15
# BACKEND=slurm submits the stage to SLURM (resources: SLURM_CONFIG's slurm section) instead of running it here.
BACKEND ?= local
SLURM_CONFIG ?= pipelines/cluster.yaml
SUBMIT = $(CLI) submit --slurm-config $(SLURM_CONFIG)
# A stage's command: here, or queued on SLURM with the very same arguments (tests/test_cli.py compares the two);
# only how it runs differs (here: --jobs/--shard; there: the slurm section's shards and resources).
RUN = $(if $(filter slurm,$(BACKEND)),$(SUBMIT),$(CLI))
HERE_ONLY = $(if $(filter slurm,$(BACKEND)),,--jobs $(JOBS) --shard $(SHARD))

CLI = $(BIN)/deflow-pipeline $(if $(STORE),--store $(STORE))
CONFIG_ARG = $(if $(CONFIG),--config $(CONFIG))
SET_ARGS = $(foreach setting,$(SET),--set $(setting)) $(if $(DRY_RUN),--dry-run)
PREPROCESS_DATA = $(if $(CONFIG),$(if $(DATASET),--dataset $(DATASET)) $(if $(SPLIT),--split $(SPLIT)),--dataset $(or $(DATASET),av2-sample) --split $(or $(SPLIT),val))

.PHONY: install extras test test-quick lint export-osf preprocess pseudolabel synth benchmark train infer eval pipeline status demo demo-figures cpu-matrix artifacts bench clean

install: $(VENV)/.installed

# torch first: installing av2 into an environment without torch would pull a multi-GB CUDA build.
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH_PIP_ARGS) "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $@

# The tests also cross-check the 2024 metric against its reference package (test-only; see pyproject's
# crosscheck extra). open3d, which it pulls, loads libusb at import: installed here where apt-get can.
$(VENV)/.crosscheck: $(VENV)/.installed
	@ldconfig -p | grep -q libusb-1.0 || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; } || \
		echo "note: libusb-1.0-0 is missing (install it as root); the bucketed cross-check test will be skipped"
	$(BIN)/python -m pip install --quiet -e '.[dev,crosscheck,viewer,tracking,seflow]'
	touch $@

# An optional part of the install, as a setting that needs it says: make extras EXTRAS=tracking (TensorBoard, W&B),
# seflow (DUFOMap, HDBSCAN), viewer (rerun); several at once: EXTRAS=tracking,viewer
extras: install
	@test -n "$(EXTRAS)" || { echo "make extras EXTRAS=<tracking|seflow|viewer>[,...]"; exit 2; }
	$(BIN)/python -m pip install --quiet -e '.[$(EXTRAS)]'

# The whole suite in two tiers: the quick one first (a broken build fails in minutes), then the slow one.
test: test-quick
	$(BIN)/python -m pytest $(PYTEST_ARGS) -m slow

# The quick tier: the tests not marked slow (no stage in a subprocess, no training beyond a few steps), in parallel.
test-quick: install $(VENV)/.crosscheck
	$(BIN)/python -m pytest -n 2 -m "not slow" --durations=10

# ruff, then mypy on src/ as pyproject's [tool.mypy] says (the pydantic plugin reads the configs' fields).
lint: install
	$(BIN)/ruff check src tests bench
	$(BIN)/python -m mypy

preprocess: install
	$(RUN) preprocess $(PREPROCESS_DATA) $(CONFIG_ARG) $(SET_ARGS) $(HERE_ONLY)

# SeFlow's pseudo-labels of a preprocessed split (labelled or not): make pseudolabel DATASET=av2 SPLIT=train
$(VENV)/.seflow: $(VENV)/.installed
	$(BIN)/python -m pip install --quiet -e '.[seflow]'
	touch $@

PSEUDOLABEL_DATA = $(if $(DATASET),--data $(DATASET)/$(or $(SPLIT),train))

pseudolabel: install $(VENV)/.seflow
	$(RUN) pseudolabel $(PSEUDOLABEL_DATA) $(CONFIG_ARG) $(SET_ARGS) $(HERE_ONLY)

artifacts: install
	$(CLI) artifacts

status: install
	$(CLI) status

DEMO_JOBS ?= 2

# The demo: synthetic AV2 logs -> frame pairs -> a small DeFlow; the real AV2 excerpt's labelled pair evaluated
# and its test-split twin packed as a challenge submission; last, the demo model's report beside the baseline.
demo: install
	$(CLI) synth --dataset demo --jobs $(DEMO_JOBS)
	$(CLI) preprocess --dataset demo --split train --jobs $(DEMO_JOBS)
	$(CLI) preprocess --dataset demo --split val --jobs $(DEMO_JOBS)
	$(CLI) train --config pipelines/demo.yaml
	$(CLI) preprocess --dataset av2-sample --split val
	$(CLI) preprocess --dataset av2-sample --split test
	$(CLI) eval --data av2-sample/val --subset all --checkpoint pipelines/demo.yaml
	$(CLI) infer --data av2-sample/test --checkpoint pipelines/demo.yaml --own-masks
	$(CLI) artifacts
	$(CLI) eval --config pipelines/demo.yaml
	@echo "demo done (store: $(or $(STORE),artifacts)): the demo model's report is the eval/<id>/report.md just above;"
	@echo "synth/ holds the synthetic AV2 logs, preprocess/ the frame pairs, train/ the model, infer/ the predictions"
	@echo "and AV2 submission.zip files (the excerpt's test log: infer/<id>/submission.zip)."

# The README's demo table (bench/demo_figures.py): the demo trained under the CPU settings it samples, then make
# demo timed from a fresh store; and the training-outcome tests over the whole CPU matrix (docs/cpu-matrix.md).
demo-figures: install
	$(BIN)/python bench/demo_figures.py measure
	$(BIN)/python bench/demo_figures.py time

cpu-matrix: install
	$(BIN)/python bench/cpu_matrix.py --write docs/cpu-matrix.md

synth: install
	$(CLI) synth --dataset $(or $(DATASET),demo) --jobs $(JOBS)

# The benchmark (docs/benchmark.md): the `bench` dataset, the paper's ablations as pipelines/benchmark/*.yaml,
# every run scored on bench-holdout/val (unseen scenes) in one eval, and docs/benchmark-results.md written from those artifacts.
# Done runs are reused, so it resumes where a killed one stopped. BENCH_PARALLEL=2 trains two runs at a time
# with one thread each (on 2 cores: 1.3x the throughput of one run on both).
BENCH_PARALLEL ?= 1
# The headline runs first (their three seeds give the spread every verdict is read against), DeFlow beside FastFlow3D,
# then DeltaFlow's rows beside DeFlow on their z range (three seeds each, then one seed of 0.5 m voxels and of equal
# CPU time), then FastFlow3D with one element of the authors' recipe
# changed at a time (docs/benchmark.md: why), then the ablations longest first: two at a time finish near
# together, and a run cut short by the clock leaves the headline done.
BENCH_RUNS = deflow fastflow3d fastflow3d-seed1 fastflow3d-seed2 deflow-seed1 deflow-seed2 \
	deflow-z8 deltaflow deltaflow-2frames deltaflow-deflow-loss deltaflow-authors-init \
	deflow-z8-seed1 deltaflow-seed1 deltaflow-2frames-seed1 deltaflow-deflow-loss-seed1 deltaflow-authors-init-seed1 \
	deflow-z8-seed2 deltaflow-seed2 deltaflow-2frames-seed2 deltaflow-deflow-loss-seed2 deltaflow-authors-init-seed2 \
	deltaflow-0.5m deltaflow-equal-compute \
	fastflow3d-pytorch-init fastflow3d-clip5 fastflow3d-invalid-excluded fastflow3d-pytorch-init-seed1 fastflow3d-pytorch-init-seed2 \
	deflow-gru8 gru-fastflow3d-loss deflow-gru2 seflow linear-deflow-loss linear-zeroflow-loss
BENCH_THREADS = $(if $(filter 1,$(BENCH_PARALLEL)),,OMP_NUM_THREADS=1)

benchmark: install $(VENV)/.seflow
	$(CLI) synth --dataset bench --jobs 2
	$(CLI) preprocess --dataset bench --split train --jobs 2
	$(CLI) preprocess --dataset bench --split val --jobs 2
	$(CLI) preprocess --dataset bench --split test --jobs 2
	$(CLI) synth --dataset bench-holdout --jobs 2
	$(CLI) preprocess --dataset bench-holdout --split val --jobs 2
	$(CLI) preprocess --dataset av2-sample --split val
	$(CLI) pseudolabel --config pipelines/benchmark/seflow.yaml --jobs 2
	printf '%s\n' $(BENCH_RUNS) | xargs -P $(BENCH_PARALLEL) -I{} env $(BENCH_THREADS) $(CLI) train --config pipelines/benchmark/{}.yaml
	$(BIN)/python bench/benchmark_report.py $(if $(STORE),--store $(STORE))
	$(BIN)/python bench/benchmark_report.py --report pipelines/benchmark/report-deltaflow.yaml \
		--fit pipelines/benchmark/train-fit-deltaflow.yaml --out docs/benchmark-deltaflow-results.md $(if $(STORE),--store $(STORE))

TRAIN_CONFIG ?= pipelines/demo.yaml
# A training stopped by Ctrl-C or a signal saves last.pt and exits 75 (make then says "Error 75"): the same make
# command resumes it.
train: install
	@$(RUN) train --config $(or $(CONFIG),$(TRAIN_CONFIG)) $(SET_ARGS) || { code=$$?; [ $$code -ne 75 ] || \
		echo "make train: stopped with a checkpoint saved (exit 75); run the same make command again to resume"; exit $$code; }

INFER_CONFIG ?= pipelines/demo.yaml
DATA ?=
CHECKPOINT ?=
# make infer [CONFIG=...] [DATA=DATASET/SPLIT|id] [CHECKPOINT=ego-motion|train id|file]
infer: install
	$(RUN) infer --config $(or $(CONFIG),$(INFER_CONFIG)) $(if $(DATA),--data $(DATA)) $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT)) $(SET_ARGS)

EVAL_CONFIG ?= pipelines/demo.yaml
# make eval [CONFIG=...] [DATA=...] [CHECKPOINT=...]: the report lands in <store>/eval/<id>/report.md
eval: install
	$(RUN) eval --config $(or $(CONFIG),$(EVAL_CONFIG)) $(if $(DATA),--data $(DATA)) $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT)) $(SET_ARGS)

# make pipeline [CONFIG=pipelines/demo.yaml] [BACKEND=slurm]: every stage the file names, in order (on SLURM: jobs
# chained by afterok; run again after a failure to resume from the failed step).
PIPELINE_CONFIG ?= pipelines/demo.yaml
pipeline: install
	$(RUN) pipeline --config $(or $(CONFIG),$(PIPELINE_CONFIG)) $(if $(filter slurm,$(BACKEND)),,--jobs $(JOBS)) $(SET_ARGS)

# The authors' per-log HDF5 layout of a preprocessed split: make export-osf DATA=av2/val OUT=/data/osf-sensor
OUT ?=
POINTS_FRAME ?= up_lidar
export-osf: install
	@test -n "$(DATA)" -a -n "$(OUT)" || { echo "make export-osf DATA=DATASET/SPLIT OUT=DIR [POINTS_FRAME=up_lidar|ego]"; exit 2; }
	$(CLI) export-osf --data $(DATA) --out $(OUT) --points-frame $(POINTS_FRAME)

bench: install
	$(BIN)/python bench/preprocess.py
	$(BIN)/python bench/synth.py
	$(BIN)/python bench/store.py
	$(BIN)/python bench/startup.py
	$(BIN)/python bench/model.py
	$(BIN)/python bench/infer_eval.py
	$(BIN)/python bench/codecs.py
	$(BIN)/python bench/loader.py

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache
