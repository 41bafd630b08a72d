# Fresh machine: `make demo` (the main job, on the embedded synthetic data) and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
PYTEST_ARGS ?=

.PHONY: install test test-all lint demo bench bench-gpu bench-accuracy bench-alignment bench-photometric bench-lidar sweep ui experts help

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,postgres,onnx,ros]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -m '' $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check src tests bench

help:
	@echo "make demo               the main job: synthetic drives, five experts, the paper's protocol, MLflow"
	@echo "make test | test-all    the fast tests | also the slow ones"
	@echo "make lint               ruff"
	@echo "make experts            the five experts on DATA_CONFIG (default conf/synthetic.yaml), PRESET"
	@echo "make sweep              the Optuna study SWEEP (default sweeps/representations.yaml), tracked in MLflow"
	@echo "make ui                 the MLflow UI of sqlite:///mlflow.db on http://127.0.0.1:5000"
	@echo "make bench              speed benchmarks (CPU, ~10 min) -> bench/results/"
	@echo "make bench-gpu          the GPU benchmark (bench/gpu.sh, one CUDA device, <= 8 min)"
	@echo "make bench-accuracy     accuracy under a fixed compute budget (~2 h on 2 CPU cores)"
	@echo "make bench-alignment | bench-photometric | bench-lidar   how far to trust a CASCADE (README)"
	@echo "make install            the virtual environment $(VENV) with the test, postgres, onnx and ros extras"

# The main job on the embedded synthetic default (settings in conf/demo.yaml): synth → 5 experts → evaluate
DEMO_ARGS ?=
demo: $(STAMP)
	$(BIN)/regnet demo $(DEMO_ARGS)

# The five experts (paper ranges) on any data config; writes runs/experts/{offline,online}.yaml.
# PRESET= (empty) trains at the data config's own size, e.g. full size for conf/kitti_paper.yaml
DATA_CONFIG ?= conf/synthetic.yaml
PRESET ?= conf/cpu_small.yaml
EXPERTS_ARGS ?=
experts: $(STAMP)
	$(BIN)/regnet experts --data-config $(DATA_CONFIG) --preset $(or $(PRESET),none) $(EXPERTS_ARGS)

SWEEP ?= sweeps/representations.yaml
SWEEP_ARGS ?=

sweep: $(STAMP)
	$(BIN)/regnet synth --out data/synthetic --preset demo --quiet
	$(BIN)/regnet sweep --config $(SWEEP) $(SWEEP_ARGS)

ui: $(STAMP)
	@echo "MLflow UI on http://127.0.0.1:5000 - open an experiment ('regnet-demo', 'representations', ...),"
	@echo "expand the parent run, tick the child runs, Compare, and plot e.g. val/rotation_mae_deg against step."
	$(BIN)/mlflow ui --backend-store-uri sqlite:///mlflow.db --host 127.0.0.1 --port 5000

# Speed benchmarks (CPU, ~10 minutes on 2 cores): JSON under bench/results/, summary in bench/results/SUMMARY.md
BENCH_ARGS ?=
bench: $(STAMP)
	$(BIN)/python bench/bench_projection.py $(BENCH_ARGS)
	$(BIN)/python bench/bench_datamodule.py $(BENCH_ARGS)
	$(BIN)/python bench/bench_synthetic.py $(BENCH_ARGS)
	$(BIN)/python bench/bench_model.py $(BENCH_ARGS)
	$(BIN)/python bench/bench_cascade.py $(BENCH_ARGS)
	$(BIN)/python bench/summary.py

# One CUDA device, at most 8 min, installs nothing: needs a CUDA torch in $(BIN)/python or PYTHON=... (bench/gpu.sh)
bench-gpu:
	bench/gpu.sh $(BENCH_ARGS)

# Accuracy under a fixed budget (conf/bench_accuracy.yaml: ~2 h on 2 CPU cores at BUDGET=1, plus 8-12 min for
# the drives the first time): trains the five experts on synthetic drives, evaluates them (±20°/1.5 m and
# ±10°/0.25 m, synthetic and the KITTI sample) beside the edge / MI baselines; bench/results/accuracy.json
# (accuracy_budget<B>.json for BUDGET != 1; a variant such as the paper's recipe,
# BENCH_ACCURACY_ARGS="--config conf/bench_accuracy_<v>.yaml", writes accuracy_<v>[_budget<B>].json)
BUDGET ?= 1
BENCH_ACCURACY_ARGS ?=
bench-accuracy: $(STAMP)
	$(BIN)/python bench/bench_accuracy.py --budget $(BUDGET) $(BENCH_ACCURACY_ARGS)
	$(BIN)/python bench/summary.py

# How far to trust regnet calibrate's alignment check: its verdicts against the truth on the KITTI sample, with
# the cascade bench-accuracy trained (or CASCADE=...); ~40 s; bench/results/alignment.json
CASCADE ?= runs/bench_accuracy/offline.yaml
bench-alignment: $(STAMP)
	$(BIN)/python bench/bench_alignment.py --cascade $(CASCADE)
	$(BIN)/python bench/summary.py

# How far a cascade's estimate moves when only the images' look changes (contrast, brightness, gamma, blur, grey),
# on the KITTI sample and the bench's held-out synthetic drive; CASCADE as above; ~1 min per cascade and drive;
# bench/results/photometric.json
bench-photometric: $(STAMP)
	$(BIN)/python bench/bench_photometric.py --cascade $(CASCADE)
	$(BIN)/python bench/summary.py

# How far a cascade's estimate moves when only the LiDAR's beam layout changes (the data sheet's HDL-64E, KITTI's,
# random ones), on held-out synthetic drives with the same streets and images, and on the KITTI sample; CASCADE as
# above; ~2 min per cascade; bench/results/lidar.json
bench-lidar: $(STAMP)
	$(BIN)/python bench/bench_lidar.py --cascade $(CASCADE)
	$(BIN)/python bench/summary.py
