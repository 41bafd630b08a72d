# conf/bench_accuracy.yaml (`make bench-accuracy`) again with training seed 1 instead of 0: e1's weight
# initialisation changes (and with it every warm-started expert's start); the training decalibrations and the
# sample order do not, since they follow data.seed (0 here, as measured), nor do the drives, steps, validation and
# test draws. Whether that schedule meets the paper's 0.28° / 6 cm, or one lucky initialisation did. Run:
# .venv/bin/python bench/bench_accuracy.py --config conf/bench_accuracy_seed1.yaml --no-baselines
# (the result is bench/results/accuracy_seed1.json). Measured (EPYC, 88 min for training and the paper's
# protocol): ±20° / ±1.5 m on the held-out drive
# 0.14° / 1.3 cm median-filtered (0.23° / 4.4 cm single-shot) against 0.15° / 2.8 cm with seed 0; the real KITTI
# sample 1.73° / 46.2 cm (seed 0: 1.80° / 34.8 cm).
extends: conf/bench_accuracy.yaml
experts:
  e1: {seed_everything: 1}
  e2: {seed_everything: 1}
  e3: {seed_everything: 1}
  e4: {seed_everything: 1}
  e5: {seed_everything: 1}
out_dir: runs/bench_accuracy_seed1
tracking_uri: sqlite:///runs/bench_accuracy_seed1/mlflow.db
