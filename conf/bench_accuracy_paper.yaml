# The paper's recipe under a fixed step budget (its network and targets: f = 100 for every expert, no normalisation;
# not its schedule: cpu_small, the demo's lr 1e-3 to 1e-4, batch 8, Xavier, warm starts, where the paper trains at
# full size with lr 1e-5, batch 1, 3 M iterations, RGB from ImageNet weights), the root of the
# bench variants (bench_accuracy_fscaled*.yaml, bench_accuracy_fhalf*.yaml; `make bench-accuracy` runs
# conf/bench_accuracy.yaml, which meets the paper's numbers on synthetic data and this recipe does not). Same keys
# as conf/demo.yaml; the budget is the step counts below (--budget 0.5 scales them all). Run:
# .venv/bin/python bench/bench_accuracy.py --config conf/bench_accuracy_paper.yaml [--budget 0.5]
# (bench/results/accuracy_paper[_budget0.5].json). Measured (cpu_small, batch 8, one torch thread + one data
# worker): the full budget, 85k steps, in 2 h 12 min of training and the paper's protocol on the 2-core AMD EPYC
# (2 h 22 min in all without the baselines): ±20° / ±1.5 m on the held-out drive 0.20° / 45.2 cm;
# --budget 0.5 in 68 min of training and the paper's protocol on the 2-core Xeon (accuracy_paper_budget0.5.json is
# a re-evaluation of those experts with the baselines, 17 min in all, commit cd7a003). On a GPU, run the same drives
# and steps at full size with a copy of this file whose fit_configs leave out conf/cpu_small.yaml.
synthetic:
  out: data/synthetic_bench
  workers: 2
  sets:
    # 2011_09_26: 12 drives of 40 frames, 0001-0010 train, 0011 validation, 0012 test
    - {drives: 12, frames: 40, seed: 7}
    # 2011_09_28: 400 drives of 4 frames, all train (8-12 min, 4.3 GB). Distinct scenes are what the x/y
    # translation needs: trained on the 10 long drives alone (400 frames, ~10 streets) every expert's x/y
    # stayed at the zero-prediction error, because the network memorises the streets instead; on a
    # y-only ±0.5 m decalibration the held-out error after 3.5k steps is 0.20 m with those 400 frames and
    # 0.05 m with 800 frames from 200 such drives (0.25 m = no information)
    - {drives: 400, frames: 4, seed: 8, date: "2011_09_28"}

fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/bench_accuracy_data.yaml]

# the demo's schedule (learning rates, warm start, EMA; see conf/demo.yaml) with ~16× its steps
experts:
  e1: {trainer.max_steps: 30000}
  e2: {trainer.max_steps: 20000}
  e3: {trainer.max_steps: 12000, model.lr: 3.0e-4}
  e4: {trainer.max_steps: 12000, model.lr: 1.0e-4}
  e5: {trainer.max_steps: 11000, model.lr: 1.0e-4}
warm_start: true

out_dir: runs/bench_paper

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
