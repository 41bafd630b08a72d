# conf/bench_accuracy_fhalf_bn_eval.yaml again with training seed 1 instead of 0 (weight initialisation of e1,
# the training decalibrations, the sample order); the same drives, steps, validation and test draws. Whether the
# paper's 0.28° / 6 cm is met by that schedule or by one lucky run. Run:
# .venv/bin/python bench/bench_accuracy.py --config conf/bench_accuracy_fhalf_bn_eval_seed1.yaml --budget 0.5 --no-baselines
# (the result is bench/results/accuracy_fhalf_bn_eval_seed1_budget0.5.json).
# Measured at --budget 0.5 (EPYC, 87 min for training and the paper's protocol, 97 min in all): ±20° / ±1.5 m
# on the held-out drive 0.12° / 3.1 cm (median-filtered; 0.23° / 5.2 cm single-shot) against 0.13° / 2.7 cm with
# seed 0; the real KITTI sample 2.0-2.4° / 55-61 cm (docs/accuracy.md).
# Measured when seed_everything also drew the training decalibrations; they now follow data.seed
# (DrawSampler, commit 2241222), so both are set.
extends: conf/bench_accuracy_fhalf_bn_eval.yaml
experts:
  e1: {seed_everything: 1, data.seed: 1}
  e2: {seed_everything: 1, data.seed: 1}
  e3: {seed_everything: 1, data.seed: 1}
  e4: {seed_everything: 1, data.seed: 1}
  e5: {seed_everything: 1, data.seed: 1}
out_dir: runs/bench_fhalf_bn_eval_seed1
