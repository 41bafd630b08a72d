# `regnet demo` / `make demo`: synthetic data → five experts trained briefly on the CPU → the offline cascade
# evaluated with the paper's protocol on the held-out drive → MLflow. Paths are relative to the repo root.

# regnet_pl.data.synthetic.generate arguments: the drives conf/synthetic.yaml trains on
# (0001-0002 train, 0003 validation, 0004 test); drives already generated are kept.
synthetic:
  out: data/synthetic
  drives: 4
  frames: 40
  seed: 0
  workers: 2

# LightningCLI configs of every expert's fit, in order (conf/experts/<expert>.yaml is added last)
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml]

# expert → extra fit overrides (LightningCLI keys), in stage order
experts:
  e1: {trainer.max_steps: 2000}
  e2: {trainer.max_steps: 900}
  e3: {trainer.max_steps: 800}
  e4: {trainer.max_steps: 800}
  e5: {trainer.max_steps: 800}

# every expert after e1 starts from the weights of the one before (regnet experts --warm-start): trained
# from scratch for 800 steps, e4 and e5 collapse to a constant output (val/loss flat at the zero-prediction
# level), because the network's Xavier init attenuates the signal ~600x by fc1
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
