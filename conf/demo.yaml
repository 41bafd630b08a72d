# `regnet demo` / `make demo`: synthetic data → five experts trained briefly on the CPU → the offline cascade
# evaluated with the paper's protocol on the held-out drive → MLflow. Paths are relative to the repo root.
# A variant can start with `extends: <settings file>` and give only what differs: mappings merge key by key
# (an expert's overrides add to the base file's), anything else replaces (conf/bench_accuracy_fscaled.yaml).

# regnet_pl.data.synthetic.generate arguments: the drives conf/synthetic.yaml trains on
# (0001-0002 train, 0003 validation, 0004 test); drives already generated are kept. Several sets of drives
# under one out: `sets: [{drives, frames, seed, date}, ...]`, each in its own date folder
# (conf/bench_accuracy_paper.yaml).
# More streets alone do not teach the demo x/y. Measured with 120 short drives of 4 frames (the first 120 of
# conf/bench_accuracy_paper.yaml's 2011_09_28 set, 1.3 GB) added to the training drives, both demos at once on
# the 2-core AMD EPYC, one seed each: every expert's val x/y stayed at its range's zero-prediction error
# (half the range) in the 5300 steps, with this file (13.7 min) and with conf/demo_bn.yaml (15.4 min).
# Rotation and z did improve (filtered, drive 0004, per axis: 0.91° / 57 cm against 1.19° / 63 cm here; 1.03° /
# 37 cm, z 1.9 cm, against 1.70° / 40 cm, z 8.7 cm, with BatchNorm; all before K followed the rounded resize,
# after which this file ended at 1.47° / 61 cm; with each draw seeded by (seed, epoch, frame) at 1.10° / 59 cm,
# and in the latest run at 1.02° / 66 cm: README "Two commands"). x/y need the accuracy bench's 42.5k steps.
synthetic:
  out: data/synthetic
  drives: 4
  frames: 40
  seed: 0
  workers: 2

# LightningCLI configs of every expert's fit, in order (conf/experts/<expert>.yaml is added last)
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml]

# expert → extra fit overrides (LightningCLI keys), in stage order. conf/demo_fit.yaml sets lr 1e-3; each
# warm-started expert fine-tunes the one before it with a smaller lr. Measured with 100 passes on the
# validation drive (0003) and the test drive (0004): with 1e-3 throughout, e4/e5 fit their own range better
# (val/loss 0.91 / 0.59 against 1.24 / 0.82) but push the cascade's yaw up at the last stage, because the
# x/y translation residual they get (~0.7 m, never learned by e1/e2 in this budget) lies far outside their
# ±0.2 / ±0.1 m and looks like yaw to them; with 3e-4 / 1e-4 / 1e-4 the mean errors fell at every stage on
# both drives. That was before K followed the rounded resize; after it, with the draws before they were seeded
# by (seed, epoch, frame), the filtered yaw on the test drive rose again at e4 and e5 (2.8° → 3.3°), but not on
# the validation drive, where the errors fall at every
# stage (filtered, per-axis means 4.18° … 1.03°, 60 cm; 40 passes). It is not the schedule: retrained from e3
# with e4/e5 at 3e-5 for 800 steps, or at 1e-4 for 300, the test drive ends at 1.456° / 1.455° (against
# 1.466°) and the validation drive at 1.008° / 0.995°. Every expert adds about -0.3° of yaw on the test drive
# (filtered yaw bias -1.56° initial, then -1.81, -2.35, -2.59, -2.97, -3.24°): a bias of that street, which the
# later stages' smaller random errors no longer outweigh. With today's draws the errors fall at every stage on
# the test drive too (filtered, per-axis means 1.10° / 59 cm, yaw bias -1.39°).
experts:
  e1: {trainer.max_steps: 2000}
  e2: {trainer.max_steps: 900}
  e3: {trainer.max_steps: 800, model.lr: 3.0e-4}
  e4: {trainer.max_steps: 800, model.lr: 1.0e-4}
  e5: {trainer.max_steps: 800, model.lr: 1.0e-4}

# every expert after e1 starts from the weights of the one before (regnet experts --warm-start): trained
# from scratch for 800 steps, e4 and e5 collapse to a constant output (val/loss flat at the zero-prediction
# level), because the network's Xavier init (PyTorch's Glorot, conf/demo_fit.yaml) attenuates the signal: at init
# fc1's input has 3.6e-4x the network input's RMS (models/nin.py). Measured with earlier draws; with this version an
# e4 from scratch (800 steps at lr 1e-4) stayed at that level until step 400, then learned the rotation
warm_start: true

out_dir: runs/demo   # experts in runs/demo/experts/<expert>/, cascades and results.json in runs/demo/

evaluate:
  data: ["2011_09_26/2011_09_26_drive_0004_sync"]   # relative to synthetic.out
  perturbations: conf/perturbations/synthetic_test_20deg_1.5m.csv
  passes: 100      # the paper's 100 passes (~40 s here)
  filter: median
  batch_size: 16

# intra-op threads of the training/evaluation process; the data worker has its own single thread
torch_threads: 1

tracking_uri: sqlite:///mlflow.db
experiment: regnet-demo
