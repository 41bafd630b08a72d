# `make bench-accuracy` (bench/bench_accuracy.py): the five experts trained under a fixed step budget on
# synthetic drives, then evaluated on held-out drives. Same keys as conf/demo.yaml; the budget is the step
# counts below (BUDGET=0.5 scales them all). Measured at BUDGET=0.5: 42.5k steps in 43 min (16.4 steps/s on
# the 2-core Xeon, cpu_small, batch 8, one torch thread + one data worker), 54 min in all; the full budget,
# 85k steps, is ~1.5 h of training and ~1 h 45 min with data generation and evaluation. On a GPU, run the
# same drives and steps at full size with a copy of this file whose fit_configs leave out conf/cpu_small.yaml.
synthetic:
  out: data/synthetic_bench
  drives: 12         # 0001-0010 train, 0011 validation, 0012 test (conf/bench_accuracy_data.yaml)
  frames: 40
  seed: 7
  workers: 2

fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/bench_accuracy_data.yaml]

# the demo's schedule (learning rates, warm start, EMA; see conf/demo.yaml) with ~16× its steps
experts:
  e1: {trainer.max_steps: 30000}
  e2: {trainer.max_steps: 20000}
  e3: {trainer.max_steps: 12000, model.lr: 3.0e-4}
  e4: {trainer.max_steps: 12000, model.lr: 1.0e-4}
  e5: {trainer.max_steps: 11000, model.lr: 1.0e-4}
warm_start: true

out_dir: runs/bench_accuracy

# the paper's protocol on the held-out drive; bench/bench_accuracy.py adds the ±10° / ±0.25 m protocol,
# the real KITTI sample and the classical baselines
evaluate:
  data: ["2011_09_26/2011_09_26_drive_0012_sync"]
  perturbations: conf/perturbations/synthetic_test_20deg_1.5m.csv
  passes: 100
  filter: median
  batch_size: 16

torch_threads: 1
tracking_uri: sqlite:///mlflow.db
experiment: regnet-bench-accuracy
