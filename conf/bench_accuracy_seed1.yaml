# conf/bench_accuracy.yaml (`make bench-accuracy`) again with training seed 1 instead of 0: e1's weight
# initialisation, the training decalibrations and the sample order change; the drives, steps, validation and
# test draws do not. Whether that schedule meets the paper's 0.28° / 6 cm, or one lucky run did. Run:
# .venv/bin/python bench/bench_accuracy.py --config conf/bench_accuracy_seed1.yaml --no-baselines
# (the result is bench/results/accuracy_seed1.json).
extends: conf/bench_accuracy.yaml
experts:
  e1: {seed_everything: 1}
  e2: {seed_everything: 1}
  e3: {seed_everything: 1}
  e4: {seed_everything: 1}
  e5: {seed_everything: 1}
out_dir: runs/bench_accuracy_seed1
tracking_uri: sqlite:///runs/bench_accuracy_seed1/mlflow.db
